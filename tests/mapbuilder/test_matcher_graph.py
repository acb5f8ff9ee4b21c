"""Priors from the pose graph, validation against it, and candidate selection."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from agent.geometry import compose, relative
from agent.mapbuilder.matcher.candidates import CandidateSelector, Footprint
from agent.mapbuilder.matcher.cycle import MatchingCycle
from agent.mapbuilder.matcher.prior import (
    compose_with_covariance,
    index_graph,
    inverse_with_covariance,
    path_prior,
    relative_pose_prior,
)
from agent.mapbuilder.matcher.validation import MatchValidator
from agent.mapbuilder.optimizer import PoseGraph
from protocol.submap import SubmapId
from tests.support.synthetic_scans import (
    Laser,
    build_submap,
    free_start,
    make_world,
    straight_path,
)

# a 271-beam laser keeps the test submaps realistic and twice as quick to ray cast
_build = partial(build_submap, laser=Laser(beams=271))


def _chain(n=5, step=(2.0, 0.0, 0.1), sigma=(0.05, 0.05, 0.01)):
    g = PoseGraph()
    info = np.diag(1.0 / np.square(sigma))
    pose = np.zeros(3)
    for k in range(n):
        g.add_node(SubmapId("r1", k), pose)
        if k:
            g.add_edge(SubmapId("r1", k - 1), SubmapId("r1", k), np.array(step), info,
                       kind="odometry")
        pose = compose(pose, step)
    g.set_fixed(SubmapId("r1", 0))
    return g


def test_covariance_propagation_matches_monte_carlo():
    rng = np.random.default_rng(0)
    a, b = np.array([1.0, 2.0, 0.5]), np.array([3.0, -1.0, 0.3])
    ca, cb = np.diag([0.001, 0.002, 0.0003]), np.diag([0.003, 0.001, 0.0002])
    _, cov = compose_with_covariance(a, ca, b, cb)
    n = 100_000
    sa = rng.multivariate_normal(a, ca, n)
    sb = rng.multivariate_normal(b, cb, n)

    def close(samples, expected):
        sd = np.sqrt(np.diag(expected))
        tol = 5 * np.outer(sd, sd) / np.sqrt(n) + 0.02 * np.abs(expected)  # sampling error
        assert (np.abs(np.cov(samples.T) - expected) <= tol).all()

    close(compose(sa, sb), cov)
    _, ci = inverse_with_covariance(a, ca)
    from agent.geometry import inverse
    close(inverse(sa), ci)


def _numpy_path_prior(index, target, source, max_depth, budget):
    """The search :func:`path_prior` runs on floats, with NumPy's matrices (the reference)."""
    best, left = None, [budget]

    def visit(node, z, cov, depth, seen):
        nonlocal best
        if left[0] <= 0:
            return
        left[0] -= 1
        if node == source:
            if best is None or np.linalg.det(cov) < best[0]:
                best = (np.linalg.det(cov), z, cov)
            return
        if depth == max_depth:
            return
        for other, ze, ce in index.adjacency[node]:
            if other not in seen:
                z2, c2 = compose_with_covariance(z, cov, ze, ce)
                if best is None or np.linalg.det(c2) < best[0]:
                    seen.add(other)
                    visit(other, z2, c2, depth + 1, seen)
                    seen.discard(other)

    visit(target, np.zeros(3), np.zeros((3, 3)), 0, {target})
    return best


@pytest.mark.parametrize(("budget", "depth"), [(40, 6), (5000, 6), (1, 6), (2, 6), (7, 6),
                                               (5000, 1), (5000, 2), (300, 3)])
def test_path_prior_on_floats_equals_the_matrix_search(budget, depth):
    """On a graph with loops (several paths, the budget cutting some searches short) the
    written-out search picks the path the matrix one picks, with the same mean and covariance
    (bar the floor both add)."""
    from agent.mapbuilder.matcher.prior import PriorOptions, _floored, index_graph

    rng = np.random.default_rng(4)
    g = PoseGraph()
    for k in range(30):
        g.add_node(k, (k * 2.0, rng.normal(0, 3), rng.normal(0, 1)))
    for k in range(29):
        g.add_edge(k, k + 1, rng.normal(0, 2, 3), np.diag(rng.uniform(5, 400, 3)))
    for _ in range(25):
        i, j = rng.choice(30, 2, replace=False)
        info = rng.normal(0, 1, (3, 3))
        g.add_edge(int(i), int(j), rng.normal(0, 2, 3), info @ info.T + np.eye(3))
    index, opt = index_graph(g), PriorOptions(max_expansions=budget, max_depth=depth)
    found = 0
    for t, s in [(0, 5), (3, 17), (10, 2), (29, 0), (7, 8)]:
        p = path_prior(g, t, s, opt, index)
        ref = _numpy_path_prior(index, t, s, opt.max_depth, budget)
        assert (p is None) == (ref is None)
        if p is not None:
            found += 1
            np.testing.assert_allclose(p.mean, ref[1], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(p.covariance, _floored(ref[2], opt), rtol=1e-9,
                                       atol=1e-12)
    assert found >= (3 if budget >= 40 and depth >= 6 else 0)


def test_path_prior_composes_the_chain_and_respects_depth():
    g = _chain()
    a, b = SubmapId("r1", 0), SubmapId("r1", 4)
    p = path_prior(g, a, b)
    assert p is not None and p.source == "path"
    np.testing.assert_allclose(p.mean, relative(g.pose(a), g.pose(b)), atol=1e-9)
    # uncertainty grows along the chain
    p2 = path_prior(g, a, SubmapId("r1", 2))
    assert np.linalg.det(p2.covariance) < np.linalg.det(p.covariance)
    from agent.mapbuilder.matcher.prior import PriorOptions
    assert path_prior(g, a, b, PriorOptions(max_depth=3)) is None


def test_prior_without_any_connection_is_flat():
    g = _chain(3)
    g.add_node(SubmapId("r2", 0), np.array([5.0, 5.0, 0.0]))
    p = relative_pose_prior(g, SubmapId("r1", 0), SubmapId("r2", 0))
    assert p.flat and p.source == "poses"


def test_graph_prior_used_when_both_are_anchored():
    g = _chain(3)
    g.add_node(SubmapId("r2", 0), np.array([5.0, 5.0, 0.0]))
    g.add_prior(SubmapId("r2", 0), np.array([5.0, 5.0, 0.0]), np.diag([0.25, 0.25, 10.0]),
                kind="gps")
    p = relative_pose_prior(g, SubmapId("r1", 0), SubmapId("r2", 0))
    assert p.source == "graph" and not p.flat
    assert 1.0 < p.covariance[0, 0] < 10.0  # about the GPS variance (2 m sigma)


def test_validation_accepts_a_consistent_loop_and_rejects_a_contradiction():
    g = _chain(5)
    a, b = SubmapId("r1", 1), SubmapId("r1", 3)
    truth = relative(g.pose(a), g.pose(b))
    info = np.diag([400.0, 400.0, 4000.0])
    v = MatchValidator()
    good = v.validate(g, a, b, truth + [0.02, -0.01, 0.002], info)
    assert good.accepted, good.reason
    bad = v.validate(g, a, b, truth + [1.5, 0.8, 0.2], info)
    assert not bad.accepted and bad.reason.startswith("error_rise")
    assert len(g.edges()) == 4  # the real graph is untouched
    with pytest.raises(ValueError, match="not in the pose graph"):
        v.validate(g, a, SubmapId("zz", 0), truth, info)


def test_gcs_candidates_prefer_untried_and_skip_joined():
    fp = {SubmapId("r1", 0): Footprint((0, 0, 10, 10)),
          SubmapId("r2", 0): Footprint((2, 2, 12, 12)),
          SubmapId("r3", 0): Footprint((4, 4, 14, 14)),
          SubmapId("r4", 0): Footprint((50, 50, 60, 60))}
    sel = CandidateSelector()
    pairs = sel.gcs_candidates(fp, joined={frozenset((SubmapId("r1", 0), SubmapId("r2", 0)))})
    keys = [frozenset(p) for p in pairs]
    assert frozenset((SubmapId("r1", 0), SubmapId("r2", 0))) not in keys
    assert all(SubmapId("r4", 0) not in k for k in keys)
    assert len(pairs) == 2
    sel.mark_tried(pairs[0], now=0.0)
    later = sel.gcs_candidates(fp, now=100.0)
    assert frozenset(later[-1]) == frozenset(pairs[0])  # tried longest ago... still last


def test_robot_candidates_are_recent_and_overlapping():
    fp = {SubmapId("r1", k): Footprint((4.0 * k, 0, 4.0 * k + 20, 20)) for k in range(10)}
    fp[SubmapId("r2", 0)] = Footprint((30, 0, 50, 20))
    pairs = CandidateSelector().robot_candidates("r1", fp)
    assert all(m.robot == "r1" and m.seq >= 6 for _, m in pairs)
    assert all(abs(o.seq - m.seq) > 2 or o.robot != "r1" for o, m in pairs)
    assert any(o == SubmapId("r2", 0) for o, _ in pairs)


def test_robot_candidates_skip_the_neighbours_of_a_submap_already_joined():
    fp = {SubmapId("r1", k): Footprint((0, 0, 20, 20)) for k in range(4)}
    fp |= {SubmapId("r2", k): Footprint((1.0 * k, 0, 1.0 * k + 20, 20)) for k in range(8)}
    mine = SubmapId("r1", 3)
    joined = [frozenset((mine, SubmapId("r2", 4)))]
    pairs = CandidateSelector().robot_candidates("r1", fp, joined)
    others = {o for o, m in pairs if m == mine and o.robot == "r2"}
    # r2:2..6 are within two of r2:4 (r2:4 itself is joined); the rest are still tried
    assert others == {SubmapId("r2", k) for k in (0, 1, 7)}
    # the other robot's submaps are tried against my other submaps as before
    assert {o for o, m in pairs if m == SubmapId("r1", 2) and o.robot == "r2"} == {
        SubmapId("r2", k) for k in range(8)}


def test_robot_candidates_leave_out_a_submap_of_mine_with_its_closures():
    fp = {SubmapId("r1", k): Footprint((0, 0, 20, 20)) for k in range(4)}
    fp |= {SubmapId(r, 0): Footprint((0, 0, 20, 20)) for r in ("r2", "r3", "r4")}
    mine = SubmapId("r1", 3)
    one = [frozenset((mine, SubmapId("r2", 0)))]
    two = [*one, frozenset((mine, SubmapId("r3", 0)))]
    sel = CandidateSelector()
    assert {o for o, m in sel.robot_candidates("r1", fp, one) if m == mine} == {
        SubmapId("r1", 0), SubmapId("r3", 0), SubmapId("r4", 0)}
    assert not [p for p in sel.robot_candidates("r1", fp, two) if p[1] == mine]


def test_gcs_candidates_still_try_the_neighbours_of_a_submap_already_joined():
    """The GCS's closures are what outvote a robot's wrong one: it leaves nothing out for
    being near a closure (a robot does, to spare its radio)."""
    fp = {SubmapId(r, k): Footprint((1.0 * k, 0, 1.0 * k + 20, 20))
          for r in ("r1", "r2") for k in range(8)}
    odometry = [frozenset((SubmapId(r, k), SubmapId(r, k + 1))) for r in ("r1", "r2")
                for k in range(7)]
    closure = frozenset((SubmapId("r1", 3), SubmapId("r2", 4)))
    sel = CandidateSelector()
    before = {frozenset(p) for p in sel.gcs_candidates(fp, odometry)}
    after = {frozenset(p) for p in sel.gcs_candidates(fp, [*odometry, closure])}
    assert closure in before and after == before - {closure}
    # odometry covers nothing either: a robot's own distant submaps are still tried
    assert frozenset((SubmapId("r1", 0), SubmapId("r1", 5))) in after


@pytest.mark.slow
def test_cycle_joins_two_robots_with_a_correct_constraint():
    world = make_world(2)
    rng = np.random.default_rng(4)
    p = free_start(world, rng)
    q = compose(p, [1.0, 0.8, 0.2])
    a, b = SubmapId("r1", 0), SubmapId("r2", 0)
    subs = {a: _build(world, straight_path(p, spacing_m=0.5), a, seed=1),
            b: _build(world, straight_path(q, spacing_m=0.5, turn_rad=0.3), b, seed=2)}
    g = PoseGraph()
    # GPS-like priors: each submap anchored with 1.5 m / 6 deg noise
    noise = np.array([1.2, -0.9, 0.08])
    g.add_node(a, p)
    g.add_node(b, q + noise)
    info = np.diag([1 / 1.5**2, 1 / 1.5**2, 1 / 0.1**2])
    g.add_prior(a, p, info, kind="gps")
    g.add_prior(b, q + noise, info, kind="gps")
    from agent.mapbuilder.matcher import MatcherOptions
    from agent.mapbuilder.matcher.matcher import SubmapMatcher
    cycle = MatchingCycle(SubmapMatcher(MatcherOptions(method="branch_bound", use_gpu=False)),
                          budget_s=30.0)
    report = cycle.run(g, subs)
    assert len(report.accepted) == 1
    c = report.accepted[0]
    truth = relative(p, q) if c.target == a else relative(q, p)
    assert np.hypot(*(c.z[:2] - truth[:2])) < 0.1
    assert cycle.rejections.as_dict() == {"accepted": 1}


@pytest.mark.slow
def test_a_robot_pass_accepts_one_closure_per_neighbourhood():
    """Two consecutive submaps of r2 both overlap r1's: r2's pass accepts the first pair and
    leaves the second, a neighbour of the first's partner, out (the GCS's takes both)."""
    world = make_world(2)
    rng = np.random.default_rng(4)
    p = free_start(world, rng)
    q0 = compose(p, [1.0, 0.8, 0.2])
    q1 = compose(q0, [0.5, 0.0, 0.0])
    a, b0, b1 = SubmapId("r1", 0), SubmapId("r2", 0), SubmapId("r2", 1)
    subs = {a: _build(world, straight_path(p, spacing_m=0.5), a, seed=1),
            b0: _build(world, straight_path(q0, spacing_m=0.5, turn_rad=0.3), b0, seed=2),
            b1: _build(world, straight_path(q1, spacing_m=0.5, turn_rad=0.3), b1, seed=3)}
    g = PoseGraph()
    noise = np.array([1.2, -0.9, 0.08])
    info = np.diag([1 / 1.5**2, 1 / 1.5**2, 1 / 0.1**2])
    g.add_node(a, p)
    g.add_prior(a, p, info, kind="gps")
    g.add_node(b0, q0 + noise)
    g.add_prior(b0, q0 + noise, info, kind="gps")
    g.add_node(b1, compose(q0 + noise, relative(q0, q1)))
    g.add_edge(b0, b1, relative(q0, q1), np.diag([1e4, 1e4, 1e5]))
    from agent.mapbuilder.matcher import MatcherOptions
    from agent.mapbuilder.matcher.candidates import CandidateOptions
    from agent.mapbuilder.matcher.matcher import SubmapMatcher

    def run(robot: str | None, covered: int = 2) -> list:
        cycle = MatchingCycle(SubmapMatcher(MatcherOptions(method="branch_bound",
                                                           use_gpu=False)),
                              selector=CandidateSelector(CandidateOptions(
                                  covered_neighbours=covered)), budget_s=60.0)
        return cycle.run(g, subs, robot=robot).accepted

    assert len(run(None)) == 2  # both pairs are right: the GCS sends both
    assert len(run("r2", covered=0)) == 2  # and so would the robot without the rule
    (c,) = run("r2")
    assert c.target == a and c.source in (b0, b1)


def test_cycle_respects_its_time_budget_and_counts_skips():
    world = make_world(2)
    p = free_start(world, np.random.default_rng(7))
    a, b = SubmapId("r1", 0), SubmapId("r2", 0)
    subs = {a: _build(world, straight_path(p, spacing_m=0.5), a, seed=1),
            b: _build(world, straight_path(compose(p, [0.5, 0.0, 0.0]), spacing_m=0.5), b,
                            seed=2)}
    g = PoseGraph()
    g.add_node(a, p)
    g.add_node(b, compose(p, [0.5, 0.0, 0.0]))
    assert MatchingCycle(budget_s=0.0).run(g, subs).tried == []
    # a nearly empty source is refused before any search, and the refusal is counted
    empty = _build(world, straight_path(p, spacing_m=0.5), b, seed=3)
    empty.occupancy[empty.occupancy > 128] = 0
    cycle = MatchingCycle(budget_s=10.0)
    report = cycle.run(g, {a: subs[a], b: empty})
    assert len(report.tried) == 1 and not report.accepted
    assert cycle.rejections.as_dict() == {"too_few_points": 1}


def test_graph_prior_is_taken_and_never_wider_than_a_path():
    # where the graph joins two submaps its marginal covariance uses every constraint: no
    # single path's composition is more certain, so the path search is skipped
    g = _chain(7)
    info = np.diag([400.0, 400.0, 4000.0])
    ends = SubmapId("r1", 1), SubmapId("r1", 6)
    g.add_edge(*ends, relative(g.pose(ends[0]), g.pose(ends[1])), info, kind="match")
    index = index_graph(g)
    for t, s in [(0, 3), (1, 6), (2, 5), (6, 0)]:
        t, s = SubmapId("r1", t), SubmapId("r1", s)
        p = relative_pose_prior(g, t, s, index=index)
        path = path_prior(g, t, s, index=index)
        assert p.source == "graph"
        assert np.linalg.det(p.covariance) <= np.linalg.det(path.covariance) * (1 + 1e-9)
