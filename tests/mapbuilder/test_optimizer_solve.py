"""SPA against gtsam's Levenberg-Marquardt on small graphs; fixed nodes, priors, gauge, kernels."""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import compose, relative
from agent.mapbuilder.optimizer import Cauchy, Huber, PoseGraph, SpaOptimizer


def _gtsam():
    """gtsam (a ``test`` extra), imported only by the tests that compare against it."""
    import gtsam  # a `test` extra: a missing install fails, never skips

    return gtsam


ODO = np.diag([50.0, 50.0, 200.0])
LOOP = np.array([[20.0, 2.0, 1.0], [2.0, 30.0, -1.5], [1.0, -1.5, 80.0]])


def _noisy_loop_graph(seed=0, n=40, loops=15, start=(0.0, 0.0)):
    """A square-ish trajectory with odometry and loop closures; initial guess = dead reckoning."""
    rng = np.random.default_rng(seed)
    truth = [np.array([start[0], start[1], 0.0])]
    for k in range(1, n):
        turn = np.pi / 2 if k % 10 == 0 else rng.normal(0, 0.05)
        truth.append(compose(truth[-1], [1.0, 0.0, turn]))
    truth = np.array(truth)
    g = PoseGraph()
    est = truth[0]
    edges = []
    for k in range(1, n):
        z = relative(truth[k - 1], truth[k]) + rng.normal(0, [0.05, 0.05, 0.03])
        edges.append((k - 1, k, z, ODO))
    for _ in range(loops):
        i, j = sorted(rng.choice(n, 2, replace=False))
        z = relative(truth[i], truth[j]) + rng.normal(0, [0.1, 0.1, 0.05])
        edges.append((int(i), int(j), z, LOOP))
    poses = [est]
    for i, _j, z, _ in edges[: n - 1]:
        poses.append(compose(poses[i], z))
    for k, p in enumerate(poses):
        g.add_node(k, p)
    for i, j, z, info in edges:
        g.add_edge(i, j, z, info)
    return g, truth


def _to_gtsam(g: PoseGraph, robust_models=None):
    gtsam = _gtsam()
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in zip(g.keys(), g.pose_array(), strict=True):
        values.insert(k, gtsam.Pose2(*p))
    for e in g.edges():
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        if e.robust is not None:
            est = (gtsam.noiseModel.mEstimator.Huber.Create(e.robust.width)
                   if e.robust.name == "huber"
                   else gtsam.noiseModel.mEstimator.Cauchy.Create(e.robust.width))
            noise = gtsam.noiseModel.Robust.Create(est, noise)
        if e.is_prior:
            fg.add(gtsam.PriorFactorPose2(e.key_i, gtsam.Pose2(*e.z), noise))
        else:
            fg.add(gtsam.BetweenFactorPose2(e.key_i, e.key_j, gtsam.Pose2(*e.z), noise))
    return fg, values


def _hold(fg, g, key):
    gtsam = _gtsam()
    fg.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(*g.pose(key)),
                                  gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-8))))


def _gtsam_lm(fg, values):
    gtsam = _gtsam()
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(fg, values, params).optimize()


def _poses_of(result, keys):
    return np.array([[result.atPose2(k).x(), result.atPose2(k).y(), result.atPose2(k).theta()]
                     for k in keys])


def test_cost_is_gtsams_graph_error():
    g, _ = _noisy_loop_graph(seed=4)
    g.add_prior(3, (2.5, 0.3, 0.1), np.diag([1.0, 2.0, 3.0]))
    fg, values = _to_gtsam(g)
    assert g.cost() == pytest.approx(fg.error(values), rel=1e-10)


def test_matches_gtsam_lm_with_first_pose_fixed():
    g, _ = _noisy_loop_graph(seed=1)
    fg, values = _to_gtsam(g)
    _hold(fg, g, 0)
    g.set_fixed(0)
    res = SpaOptimizer().optimize(g)
    expected = _gtsam_lm(fg, values)
    assert res.converged
    assert res.cost_after < res.cost_before
    assert res.cost_after == pytest.approx(fg.error(expected), rel=1e-6)
    np.testing.assert_allclose(g.pose_array(), _poses_of(expected, g.keys()), atol=1e-5)


def test_gauge_fixed_per_component_without_priors():
    a, _ = _noisy_loop_graph(seed=2, n=20, loops=5)
    b, _ = _noisy_loop_graph(seed=3, n=20, loops=5, start=(50.0, 0.0))
    g = PoseGraph()
    for src, off in ((a, 0), (b, 100)):
        for k, p in zip(src.keys(), src.pose_array(), strict=True):
            g.add_node(k + off, p)
        for e in src.edges():
            g.add_edge(e.key_i + off, e.key_j + off, e.z, e.information)
    first_a, first_b = g.pose(0), g.pose(100)
    fg, values = _to_gtsam(g)
    _hold(fg, g, 0)
    _hold(fg, g, 100)
    res = SpaOptimizer().optimize(g)
    np.testing.assert_array_equal(g.pose(0), first_a)
    np.testing.assert_array_equal(g.pose(100), first_b)
    assert res.cost_after == pytest.approx(fg.error(_gtsam_lm(fg, values)), rel=1e-6)


def test_fixed_nodes_are_held_exactly_and_shrink_the_system():
    g, _ = _noisy_loop_graph(seed=5)
    fixed = [0, 7, 8, 21, 30]
    held = {k: g.pose(k) for k in fixed}
    fg, values = _to_gtsam(g)
    for k in fixed:
        g.set_fixed(k)
        _hold(fg, g, k)
    res = SpaOptimizer().optimize(g)
    for k in fixed:
        np.testing.assert_array_equal(g.pose(k), held[k])
    assert res.free_nodes == len(g) - len(fixed)
    assert res.cost_after == pytest.approx(fg.error(_gtsam_lm(fg, values)), rel=1e-6)


def test_priors_anchor_the_graph_in_the_fleet_frame():
    g, truth = _noisy_loop_graph(seed=6)
    rng = np.random.default_rng(0)
    gps = np.diag([4.0, 4.0, 1e-2])
    for k in range(0, len(g), 3):
        g.add_prior(k, truth[k] + rng.normal(0, [0.5, 0.5, 0.1]), gps, kind="gps")
    fg, values = _to_gtsam(g)
    res = SpaOptimizer().optimize(g)
    assert res.free_nodes == len(g)  # anchored by priors: no gauge node held
    assert res.cost_after == pytest.approx(fg.error(_gtsam_lm(fg, values)), rel=1e-6)


@pytest.mark.parametrize("kernel", [Huber(1.0), Cauchy(1.0)])
def test_robust_kernels_match_gtsam_and_down_weight_an_outlier(kernel):
    g, _ = _noisy_loop_graph(seed=7)
    bad = g.add_edge(2, 30, (5.0, -4.0, 1.0), LOOP, kind="match", robust=kernel)
    for e in g.edges():
        if e.key_j is not None and e.key_j - e.key_i > 1 and e.edge_id != bad:
            g.remove_edge(e.edge_id)
            g.add_edge(e.key_i, e.key_j, e.z, e.information, kind="match", robust=kernel)
    fg, values = _to_gtsam(g)
    assert g.cost() == pytest.approx(fg.error(values), rel=1e-9)
    _hold(fg, g, 0)
    g.set_fixed(0)
    res = SpaOptimizer().optimize(g)
    assert res.cost_after <= fg.error(_gtsam_lm(fg, values)) * (1 + 1e-4)
    # The outlier keeps its residual instead of bending the map: the other constraints fit far
    # better than in the same graph solved without kernels.
    plain = PoseGraph()
    for k, p in zip(g.keys(), values_poses(values, g.keys()), strict=True):
        plain.add_node(k, p)
    for e in g.edges():
        plain.add_edge(e.key_i, e.key_j, e.z, e.information, edge_id=e.edge_id)
    plain.set_fixed(0)
    SpaOptimizer().optimize(plain)
    robust_chi2, plain_chi2 = g.edge_errors(), plain.edge_errors()
    others = [e for e in robust_chi2 if e != bad]
    assert robust_chi2[bad] > plain_chi2[bad]
    assert sum(robust_chi2[e] for e in others) < 0.5 * sum(plain_chi2[e] for e in others)


def values_poses(values, keys):
    return _poses_of(values, keys)


def test_incremental_cycle_takes_one_or_two_iterations():
    g, _ = _noisy_loop_graph(seed=8, n=60, loops=25)
    opt = SpaOptimizer()
    opt.optimize(g)
    rng = np.random.default_rng(1)
    for step in range(5):
        new = 1000 + step
        last = g.keys()[-1]
        z = np.array([1.0, 0.0, 0.05])
        g.add_node(new, compose(g.pose(last), z + rng.normal(0, 0.02, 3)))
        g.add_edge(last, new, z, ODO)
        for other in rng.choice(50, 2, replace=False):
            zo = relative(g.pose(int(other)), g.pose(new)) + rng.normal(0, 0.02, 3)
            g.add_edge(int(other), new, zo, LOOP)
        res = opt.optimize(g)
        assert res.converged
        assert res.iterations <= 2
        assert res.cost_after == pytest.approx(g.cost(), rel=1e-9)


def test_incremental_with_most_nodes_fixed_reports_the_full_cost():
    g, _ = _noisy_loop_graph(seed=11, n=60, loops=25)
    for k in range(54):
        g.set_fixed(k)
    opt = SpaOptimizer()
    opt.optimize(g)
    rng = np.random.default_rng(2)
    for step in range(4):
        new = 2000 + step
        last = g.keys()[-1]
        g.add_node(new, compose(g.pose(last), [1.0, 0.0, 0.0]))
        g.add_edge(last, new, [1.0, 0.0, 0.0], ODO)
        # a new constraint between two fixed nodes only changes the constant part of the cost
        a, b = (int(v) for v in rng.choice(54, 2, replace=False))
        g.add_edge(a, b, relative(g.pose(a), g.pose(b)) + 0.1, LOOP)
        res = opt.optimize(g)
        assert res.free_nodes == len(g) - 54
        assert res.cost_after == pytest.approx(g.cost(), rel=1e-9)
    g.set_pose(3, g.pose(3) + 0.5)  # moving a fixed node changes the constant part too
    moved = g.cost()
    assert opt.optimize(g).cost_before == pytest.approx(moved, rel=1e-9)


def test_neighbourhood_fixes_its_boundary():
    g, _ = _noisy_loop_graph(seed=9, loops=0)
    sub = g.neighbourhood([10], depth=2)
    assert sorted(sub.keys()) == [8, 9, 10, 11, 12]
    assert sub.is_fixed(8) and sub.is_fixed(12) and not sub.is_fixed(10)
    assert sub.num_edges == 4
    before = sub.pose(8)
    SpaOptimizer().optimize(sub)
    np.testing.assert_array_equal(sub.pose(8), before)


def test_all_nodes_fixed_is_a_no_op():
    g, _ = _noisy_loop_graph(seed=10, n=5, loops=1)
    for k in g.keys():
        g.set_fixed(k)
    before = g.pose_array()
    res = SpaOptimizer().optimize(g)
    assert res.iterations == 0 and res.cost_after == pytest.approx(g.cost())
    np.testing.assert_array_equal(g.pose_array(), before)


def test_intel_matches_gtsam(datasets):
    gtsam = _gtsam()
    from agent.io.posegraph_files import read_posegraph

    path = datasets / "posegraph/se-sync/intel.g2o"
    if not path.is_file():
        pytest.fail(f"dataset file missing: {path}", pytrace=False)
    g = read_posegraph(path)
    fg, values = gtsam.readG2o(str(path), False)
    _hold(fg, g, 0)
    g.set_fixed(0)
    res = SpaOptimizer().optimize(g)
    expected = gtsam.LevenbergMarquardtOptimizer(fg, values,
                                                 gtsam.LevenbergMarquardtParams()).optimize()
    assert res.cost_after <= fg.error(expected) * (1 + 1e-3)


def test_optimize_local_moves_only_the_neighbourhood():
    g, _ = _noisy_loop_graph(seed=12, n=40, loops=0)
    g.set_fixed(0)
    SpaOptimizer().optimize(g)
    g.add_edge(30, 34, (3.8, 0.3, 0.1), LOOP, kind="match")
    before = g.pose_array()
    res = SpaOptimizer().optimize_local(g, [30, 34], depth=2)
    moved = np.flatnonzero(np.abs(g.pose_array() - before).max(axis=1) > 0)
    assert res.converged and res.cost_after < res.cost_before
    assert set(moved.tolist()) <= {29, 30, 31, 32, 33, 34, 35} and len(moved) > 0
    assert not ({28, 36} & set(moved.tolist()))  # boundary nodes were held


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_bad_initial_guess_still_reaches_gtsams_minimum(seed):
    # Large heading errors in the initial guess: the solve goes through big, strongly
    # nonlinear steps, where stale-factor (chord) steps must not fake convergence.
    g, _ = _noisy_loop_graph(seed=seed, n=50, loops=30)
    rng = np.random.default_rng(seed)
    for k in g.keys()[1:]:
        g.set_pose(k, g.pose(k) + np.r_[rng.normal(0, 1.0, 2), rng.normal(0, 0.4)])
    fg, values = _to_gtsam(g)
    _hold(fg, g, 0)
    g.set_fixed(0)
    res = SpaOptimizer().optimize(g)
    expected = fg.error(_gtsam_lm(fg, values))
    assert res.converged
    assert res.cost_after <= expected * (1 + 1e-6)


def test_natural_and_minimum_degree_patterns_give_the_same_step():
    """The optimiser's patterns leave the free nodes in their natural order (qdldl orders the
    matrix itself): the Gauss-Newton step per node equals the one of a minimum-degree pattern."""
    from agent.mapbuilder.optimizer.spa import _Objective
    from agent.mapbuilder.optimizer.system import build_pattern, factorize_spd

    g, _ = _noisy_loop_graph(seed=5, n=80, loops=30)
    g.set_fixed(0)
    a = g.arrays()
    x = np.ascontiguousarray(a["poses"].T)
    steps = []
    for order in (True, False):
        pat = build_pattern(a, g.structure_version, order=order)
        lin = _Objective(a, pat.e_act, pat.p_act).linearize(pat, x)
        step = factorize_spd(pat, lin.hessian).solve(-lin.g).reshape(-1, 3)
        free = np.flatnonzero(pat.pos >= 0)
        per_node = np.zeros((len(g), 3))
        per_node[free] = step[pat.pos[free]]
        steps.append(per_node)
    assert not np.array_equal(*(build_pattern(a, 0, order=o).pos for o in (True, False)))
    np.testing.assert_allclose(steps[0], steps[1], rtol=1e-8, atol=1e-10)
    assert np.abs(steps[0]).max() > 1e-3


def test_incremental_solves_reach_the_fresh_solve_of_the_same_graph():
    """Growth step by step with one optimiser (its pattern, order and held-edge chunks reused,
    local re-solves between) ends where a fresh optimiser ends on the same graph built from
    the same first guesses and solved once."""
    g, _ = _noisy_loop_graph(seed=9, n=60, loops=20)
    g.set_fixed(0)
    ref = g.copy()
    opt = SpaOptimizer()
    opt.optimize(g)
    rng = np.random.default_rng(3)
    for step in range(12):
        new, last = 2000 + step, g.keys()[-1]
        z = np.array([1.0, 0.0, 0.05])
        other = int(rng.integers(0, 55))
        guess = compose(g.pose(last), z + rng.normal(0, 0.05, 3))
        zo = relative(g.pose(other), guess) + rng.normal(0, 0.05, 3)
        for graph in (g, ref):
            graph.add_node(new, guess)
            graph.add_edge(last, new, z, ODO)
            graph.add_edge(other, new, zo, LOOP)
        if step % 3 == 2:
            opt.optimize(g)
        else:
            opt.optimize_local(g, [last, new, other], depth=3)
    opt.optimize(g)
    assert SpaOptimizer().optimize(ref).converged
    np.testing.assert_allclose(g.pose_array(), ref.pose_array(), atol=1e-5)
    assert g.cost() == pytest.approx(ref.cost(), rel=1e-6)
