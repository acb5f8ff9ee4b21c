"""Joining robots that start in unknown frames: two robots drive the same street of a synthetic
world (ray-cast submaps), each in its own frame; the replay pipeline's global search must find
agreeing matches, join the two components and place the second robot where it truly was."""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import compose, relative
from agent.replay import ReplayPipeline
from agent.slam import OdometryConstraint, SubmapClosed
from protocol.submap import SubmapId
from tests.support.synthetic_scans import build_submap, free_start, make_world, straight_path


def _events(world, starts, robot, seed):
    """Closes and odometry constraints of a robot whose submaps start at world ``starts``."""
    info = np.diag([1e4, 1e4, 1e5])
    batches = []
    for k, p in enumerate(starts):
        sm = build_submap(world, straight_path(p, 4.0), SubmapId(robot, k), seed=seed + k)
        batch = [SubmapClosed(sm)]
        if k + 1 < len(starts):
            batch.append(OdometryConstraint(SubmapId(robot, k), SubmapId(robot, k + 1),
                                            relative(p, starts[k + 1]), info))
        batches.append(batch)
    return batches


@pytest.mark.slow
def test_two_robots_in_unknown_frames_are_joined() -> None:
    world = make_world(seed=3)
    start = free_start(world, np.random.default_rng(5), length_m=24.0)
    line = straight_path(start, 24.0, spacing_m=4.0)[:6]  # six submap origins, 4 m apart
    offset = np.array([0.4, 0.3, 0.08])  # robot b drives the same street a little off a's line
    b_starts = compose(line, offset)
    pipe = ReplayPipeline("carmen")
    pipe.start(["a", "b"])
    for batch in _events(world, line, "a", 0):
        pipe.consume(batch)
    joined_at = None
    for k, batch in enumerate(_events(world, b_starts, "b", 100)):
        pipe.consume(batch)
        if joined_at is None and len(pipe.components()) == 1:
            joined_at = k
    pipe.finish()
    g = pipe.graph
    assert pipe.inter_robot >= 2
    assert pipe.components() == [["a", "b"]]
    # b's first submaps see one place: the join waits until the free-space check can pool
    # over the full count of b's closed submaps it is designed for
    assert joined_at is not None and joined_at >= pipe.profile.global_search.join_sources
    for k in range(6):
        est = relative(g.pose(SubmapId("a", 0)), g.pose(SubmapId("b", k)))
        true = relative(line[0], b_starts[k])
        assert np.hypot(*(est[:2] - true[:2])) < 0.15, (k, est, true)
        assert abs(est[2] - true[2]) < np.radians(1.0), (k, est, true)


def test_a_loop_correction_is_checked_against_the_free_space_seen_before() -> None:
    """A robot drives a street (submaps 0-5) and comes back along it (15-17, far enough in its
    sequence to count as a revisit): moved onto its true place the revisit's walls fall on the
    walls seen the first time; moved 1.5 m or 20 deg off they fall on space seen free."""
    world = make_world(seed=3)
    start = free_start(world, np.random.default_rng(5), length_m=24.0)
    line = straight_path(start, 24.0, spacing_m=4.0)[:6]
    pipe = ReplayPipeline("carmen")
    pipe.start(["a"])
    for batch in _events(world, line, "a", 0):
        pipe.consume(batch)
    back = [(15 + k, line[k]) for k in range(3)]
    info = np.diag([1e4, 1e4, 1e5])
    prev = (5, line[5])
    for seq, p in back:
        sid = SubmapId("a", seq)
        pipe.consume([OdometryConstraint(SubmapId("a", prev[0]), sid, relative(prev[1], p),
                                         info)])
        pipe.consume([SubmapClosed(build_submap(world, straight_path(p, 4.0), sid,
                                                seed=50 + seq))])
        prev = (seq, p)
    source, target = SubmapId("a", 17), SubmapId("a", 2)
    true = relative(line[2], line[2])
    count = pipe.profile.global_search.conflict_sources  # as the loop-correction path asks
    assert pipe._consistent_join(source, target, true, count)
    for off in ([1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, np.radians(20.0)]):
        assert not pipe._consistent_join(source, target, compose(true, np.array(off)),
                                         count), off


def test_a_removed_match_leaves_the_graph_and_counts_as_they_were() -> None:
    """A confirmed correction whose mate fails validation is taken out again: the edge and the
    counts of loop closures and inter-robot matches return to what they were."""
    pipe = ReplayPipeline("carmen")
    pipe.start(["a", "b"])
    a, b = SubmapId("a", 0), SubmapId("b", 0)
    edges, closures, inter = pipe.graph.num_edges, pipe.loop_closures, pipe.inter_robot
    info = np.diag([1e4, 1e4, 1e5])
    edge = pipe._add_match(a, b, np.array([1.0, 0.0, 0.0]), info)
    assert (pipe.graph.num_edges, pipe.loop_closures, pipe.inter_robot) == \
        (edges + 1, closures + 1, inter + 1)
    pipe._remove_match(edge, a, b)
    assert (pipe.graph.num_edges, pipe.loop_closures, pipe.inter_robot) == \
        (edges, closures, inter)
    assert not [e for e in pipe.graph.edges() if e.kind == "match"]
