"""Marginal and relative covariances against dense inverses of a finite-difference Hessian."""

from __future__ import annotations

import numpy as np

from agent.geometry import compose, relative
from agent.mapbuilder.optimizer import (
    PoseGraph,
    SpaOptimizer,
    marginal_covariance,
    relative_covariance,
)


def _graph(seed=0, n=12):
    rng = np.random.default_rng(seed)
    g = PoseGraph()
    truth = [np.zeros(3)]
    for _ in range(1, n):
        truth.append(compose(truth[-1], [1.0, 0.2, rng.normal(0.3, 0.1)]))
    for k, p in enumerate(truth):
        g.add_node(k, p + rng.normal(0, 0.05, 3))
    info = np.array([[40.0, 5.0, 2.0], [5.0, 30.0, -3.0], [2.0, -3.0, 90.0]])
    for k in range(1, n):
        g.add_edge(k - 1, k, relative(truth[k - 1], truth[k]) + rng.normal(0, 0.05, 3), info)
    for _ in range(6):
        i, j = sorted(rng.choice(n, 2, replace=False))
        g.add_edge(int(i), int(j), relative(truth[i], truth[j]) + rng.normal(0, 0.05, 3), info)
    g.add_prior(5, truth[5], np.diag([2.0, 3.0, 10.0]))
    SpaOptimizer().optimize(g)
    return g


def _log(p: np.ndarray) -> np.ndarray:
    """SE(2) logarithm, written out independently of the optimiser's vectorised version."""
    t = p[2]
    if abs(t) < 1e-12:
        return p.copy()
    v = np.array([[np.sin(t) / t, -(1 - np.cos(t)) / t], [(1 - np.cos(t)) / t, np.sin(t) / t]])
    return np.r_[np.linalg.solve(v, p[:2]), t]


def _whitened_residuals(g: PoseGraph, flat: np.ndarray) -> np.ndarray:
    """All residuals, whitened by the Cholesky factor of each information matrix."""
    x = flat.reshape(-1, 3)
    out = []
    for e in g.edges():
        i = g.keys().index(e.key_i)
        if e.is_prior:
            r = _log(relative(e.z, x[i]))
        else:
            j = g.keys().index(e.key_j)
            r = _log(relative(e.z, relative(x[i], x[j])))
        out.append(np.linalg.cholesky(e.information).T @ r)
    return np.concatenate(out)


def _dense_covariance(g: PoseGraph, held: list[int]) -> np.ndarray:
    """(J^T J)^-1 over the free poses, J by central differences, held nodes removed."""
    x0 = g.pose_array().reshape(-1)
    h = 1e-6
    cols = []
    for c in range(len(x0)):
        d = np.zeros_like(x0)
        d[c] = h
        cols.append((_whitened_residuals(g, x0 + d) - _whitened_residuals(g, x0 - d)) / (2 * h))
    jac = np.column_stack(cols)
    keep = [c for c in range(len(x0)) if c // 3 not in held]
    cov = np.zeros((len(x0), len(x0)))
    j = jac[:, keep]
    cov[np.ix_(keep, keep)] = np.linalg.inv(j.T @ j)
    return cov


def test_marginal_covariance_matches_dense_inverse():
    g = _graph()
    dense = _dense_covariance(g, held=[])
    for key in (0, 4, 11):
        np.testing.assert_allclose(marginal_covariance(g, key),
                                   dense[3 * key : 3 * key + 3, 3 * key : 3 * key + 3],
                                   rtol=1e-4, atol=1e-9)


def test_fixed_node_has_zero_covariance_and_others_are_relative_to_it():
    g = _graph(seed=1)
    g.set_fixed(3)
    dense = _dense_covariance(g, held=[3])
    np.testing.assert_array_equal(marginal_covariance(g, 3), np.zeros((3, 3)))
    np.testing.assert_allclose(marginal_covariance(g, 9), dense[27:30, 27:30], rtol=1e-4)


def test_relative_covariance_matches_dense_propagation():
    g = _graph(seed=2)
    dense = _dense_covariance(g, held=[])
    i, j = 2, 9
    xi, xj = g.pose(i), g.pose(j)
    jac = np.zeros((3, 6))
    h = 1e-6
    for c in range(6):
        d = np.zeros(6)
        d[c] = h
        plus = relative(xi + d[:3], xj + d[3:])
        minus = relative(xi - d[:3], xj - d[3:])
        jac[:, c] = (plus - minus) / (2 * h)
    idx = list(range(3 * i, 3 * i + 3)) + list(range(3 * j, 3 * j + 3))
    expected = jac @ dense[np.ix_(idx, idx)] @ jac.T
    np.testing.assert_allclose(relative_covariance(g, i, j), expected, rtol=1e-4, atol=1e-9)


def test_marginal_covariance_matches_gtsam_marginals():
    import gtsam  # a `test` extra: a missing install fails, never skips
    g = _graph(seed=3)
    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in zip(g.keys(), g.pose_array(), strict=True):
        values.insert(k, gtsam.Pose2(*p))
    for e in g.edges():
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        if e.is_prior:
            fg.add(gtsam.PriorFactorPose2(e.key_i, gtsam.Pose2(*e.z), noise))
        else:
            fg.add(gtsam.BetweenFactorPose2(e.key_i, e.key_j, gtsam.Pose2(*e.z), noise))
    marg = gtsam.Marginals(fg, values)
    for key in (1, 7):
        # gtsam's covariance is in the pose's local frame; ours in the fleet frame.
        c, s = np.cos(g.pose(key)[2]), np.sin(g.pose(key)[2])
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        expected = rot @ marg.marginalCovariance(key) @ rot.T
        np.testing.assert_allclose(marginal_covariance(g, key), expected, rtol=1e-5, atol=1e-10)


def test_cached_factor_follows_pose_and_structure_changes():
    g = _graph(seed=4)
    first = marginal_covariance(g, 6)
    np.testing.assert_array_equal(marginal_covariance(g, 6), first)  # cached, same answer
    g.set_pose(6, g.pose(6) + np.array([0.0, 0.0, 0.3]))
    np.testing.assert_allclose(marginal_covariance(g, 6), marginal_covariance(g.copy(), 6))
    assert not np.allclose(marginal_covariance(g, 6), first)
    g.add_prior(6, g.pose(6), np.eye(3) * 100.0)
    np.testing.assert_allclose(marginal_covariance(g, 6), marginal_covariance(g.copy(), 6))
    assert np.trace(marginal_covariance(g, 6)) < 0.1 * np.trace(first)


def test_many_pairs_sharing_a_node_match_the_dense_inverse():
    # a matching pass asks for one node against many: the factor keeps solved node columns
    # (and drops the oldest past COLUMNS_KEPT), every pair still exact
    from agent.mapbuilder.optimizer import covariance

    g = _graph(seed=4, n=30)
    dense = _dense_covariance(g, held=[])
    pairs = [(5, j) for j in range(6, 30)] + [(j, 29) for j in range(0, 29, 3)]
    assert len({n for p in pairs for n in p}) > covariance.COLUMNS_KEPT
    for i, j in pairs:
        got = covariance._joint_covariance(g, [i, j])  # noqa: SLF001
        idx = list(range(3 * i, 3 * i + 3)) + list(range(3 * j, 3 * j + 3))
        np.testing.assert_allclose(got, dense[np.ix_(idx, idx)], rtol=1e-4, atol=1e-9)
    assert len(covariance._factor_for(g).columns) == covariance.COLUMNS_KEPT  # noqa: SLF001
