"""The keyframe scorer: relation pairs (neighbours and loops), aligned ATE, wrong closures."""

from __future__ import annotations

import numpy as np
import pytest

from agent.eval.closures import judge_with_poses, judge_with_relations
from agent.eval.keyframe_relations import PairOptions, aligned_ate, keyframe_pairs
from agent.eval.relations import Relations, relations_error
from agent.geometry import compose, inverse, relative
from agent.mapbuilder.optimizer import PoseGraph
from agent.replay.pipeline import ReplayResult
from protocol.submap import SubmapId


def _square_loop(laps=2, side=10, step=1.0):
    """A robot driving a square ``laps`` times, one keyframe per ``step`` metres."""
    poses = []
    for _ in range(laps):
        for k in range(4):
            heading = k * np.pi / 2
            corner = [(0, 0), (side, 0), (side, side), (0, side)][k]
            for s in np.arange(0, side, step):
                poses.append([corner[0] + s * np.cos(heading), corner[1] + s * np.sin(heading),
                              heading])
    return np.array(poses)


def test_pairs_neighbours_and_loops() -> None:
    p = _square_loop()
    n = len(p)                                           # 80 keyframes, 40 per lap
    t = np.arange(n, dtype=float)
    pairs = keyframe_pairs(t, p)
    assert (~pairs.loop).sum() == n - 1
    nb = ~pairs.loop
    assert (pairs.j[nb] - pairs.i[nb] == 1).all()
    # loops: each keyframe of lap 1 pairs with the same place of lap 2 (0 m away), and the
    # last of lap 2 (1 m before the start, turned 90 deg) with lap 2's first
    li, lj = pairs.i[pairs.loop], pairs.j[pairs.loop]
    assert li.tolist() == [*range(40), 40] and lj.tolist() == [*range(40, 80), 79]
    # the relations carry the true relative poses
    assert np.allclose(pairs.relations.delta[pairs.loop][:40], 0.0, atol=1e-9)
    # the same trajectory gives the same pairs
    again = keyframe_pairs(t, p)
    assert np.array_equal(again.i, pairs.i) and np.array_equal(again.j, pairs.j)


def _loops(pairs):
    return set(zip(pairs.i[pairs.loop].tolist(), pairs.j[pairs.loop].tolist(), strict=True))


def test_loop_pairs_need_a_revisit_and_an_overlapping_view() -> None:
    p = _square_loop(laps=1)
    pairs = keyframe_pairs(np.arange(len(p), dtype=float), p)
    # one lap: the corners' neighbours are near in space but only 1-2 m apart along the path
    assert pairs.loops == 1                              # the last keyframe beside the first
    # a second pass over the first 10 places: a loop pair each when it looks the same way,
    # none when it looks the other way (a 180 deg scanner sees other walls)
    same = np.vstack([p, p[:10]])
    revisits = {(k, k + 40) for k in range(10)}
    pairs = keyframe_pairs(np.arange(50.0), same)
    assert revisits <= _loops(pairs)
    reverse = same.copy()
    reverse[40:, 2] += np.pi
    pairs = keyframe_pairs(np.arange(50.0), reverse, PairOptions(loop_max_turn_deg=90.0))
    assert not revisits & _loops(pairs)


def test_perfect_trajectory_scores_zero_and_a_known_error_scores_it() -> None:
    p = _square_loop()
    t = np.arange(len(p), dtype=float)
    pairs = keyframe_pairs(t, p)
    frame = np.array([5.0, -3.0, 0.7])                  # any global frame
    est = compose(frame, p)
    r = relations_error(t, est, pairs.relations)
    assert r.n == len(pairs) and r.trans_mean < 1e-9 and r.rot_mean < 1e-9
    ate = aligned_ate(t, est, t, p)
    assert ate.rmse < 1e-9
    # every estimated pose 0.1 m off sideways in its own frame: relations unchanged
    # in translation, ATE 0.1 m after alignment (the shift is in each pose's own frame,
    # which turns with the square, so no rigid transform undoes it)
    shifted = compose(est, np.array([0.0, 0.1, 0.0]))
    assert aligned_ate(t, shifted, t, p).rmse == pytest.approx(0.1, abs=0.02)
    # one keyframe 0.2 m off: each relation touching it errs by 0.2 m
    bad = est.copy()
    bad[10] = compose(bad[10], [0.2, 0.0, 0.0])
    r = relations_error(t, bad, pairs.relations)
    touching = (pairs.i == 10) | (pairs.j == 10)
    assert r.trans_errors.max() == pytest.approx(0.2)
    assert np.count_nonzero(r.trans_errors > 0.1) == touching.sum()


def _result_with_closure(p, z_error):
    """A replay result: two submaps (scans 0-39, 40-79) and one match between them whose
    measurement is off by ``z_error``."""
    sids = [SubmapId("r1", 0)] * 40 + [SubmapId("r1", 1)] * 40
    origin = {SubmapId("r1", 0): p[0], SubmapId("r1", 1): p[40]}
    local = np.array([relative(origin[s], q) for s, q in zip(sids, p, strict=True)])
    g = PoseGraph()
    g.add_node(SubmapId("r1", 0), origin[SubmapId("r1", 0)])
    g.add_node(SubmapId("r1", 1), origin[SubmapId("r1", 1)])
    z = compose(relative(origin[SubmapId("r1", 0)], origin[SubmapId("r1", 1)]), z_error)
    g.add_edge(SubmapId("r1", 0), SubmapId("r1", 1), z, np.eye(3), kind="match")
    t = np.arange(len(p), dtype=float)
    return ReplayResult(stamps=t, poses=p, robots=["r1"] * len(p), graph=g, submaps={},
                        loop_closures=1, inter_robot=0, components=[["r1"]], rejections={},
                        match_tries=1, scan_submaps=sids, local_poses=local), t


@pytest.mark.parametrize("err,wrong", [((0.05, 0.0, 0.01), 0), ((0.35, 0.0, 0.0), 1),
                                       ((0.0, 0.0, np.radians(3.5)), 1)])
def test_closures_judged_against_poses_and_relations(err, wrong) -> None:
    p = _square_loop()
    res, t = _result_with_closure(p, np.array(err))
    v = judge_with_poses(res, t, p)
    assert (v.accepted, v.judged, v.wrong) == (1, 1, wrong)
    assert v.trans_err[0] == pytest.approx(np.hypot(*err[:2]), abs=1e-9)
    # a relation between a scan of each submap judges it the same way
    rel = Relations(t1=np.array([3.0]), t2=np.array([45.0]),
                    delta=relative(p[3], p[45])[None])
    v = judge_with_relations(res, rel)
    assert (v.accepted, v.judged, v.wrong) == (1, 1, wrong)
    assert v.trans_err[0] == pytest.approx(np.hypot(*err[:2]), abs=1e-9)
    # reversed (t1 in the source submap)
    rel = Relations(t1=np.array([45.0]), t2=np.array([3.0]),
                    delta=relative(p[45], p[3])[None])
    assert judge_with_relations(res, rel).wrong == wrong
    # no relation spans the two submaps: unjudged
    rel = Relations(t1=np.array([3.0]), t2=np.array([5.0]), delta=relative(p[3], p[5])[None])
    v = judge_with_relations(res, rel)
    assert (v.judged, v.unjudged) == (0, 1)


def test_closures_relations_first_then_poses() -> None:
    from agent.eval.closures import judge_closures

    p = _square_loop()
    res, t = _result_with_closure(p, np.array([0.5, 0.0, 0.0]))
    # a relation that says the closure is right (it is 0.5 m off the poses) wins over them
    truth_z = res.graph.edges()[0].z
    local = res.local_poses
    delta = compose(compose(inverse(local[3]), truth_z), local[45])
    rel = Relations(t1=np.array([3.0]), t2=np.array([45.0]), delta=delta[None])
    assert judge_closures(res, rel, t, p).wrong == 0
    # no relation spans it: the poses judge it
    far = Relations(t1=np.array([3.0]), t2=np.array([5.0]), delta=relative(p[3], p[5])[None])
    v = judge_closures(res, far, t, p)
    assert (v.judged, v.wrong) == (1, 1)
    # neither: unjudged
    v = judge_closures(res, far, t[:0], p[:0])
    assert (v.judged, v.unjudged) == (0, 1)
