"""The residual convention against gtsam's factors, and our Jacobians against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.optimizer.residuals import between_linearize, prior_linearize


def _random_poses(rng, m, spread=np.pi):
    xy = rng.normal(0, 5, (m, 2))
    return np.column_stack([xy, rng.uniform(-spread, spread, m)])


def test_between_error_is_gtsams_logmap():
    import gtsam  # a `test` extra: a missing install fails, never skips
    rng = np.random.default_rng(1)
    xi, xj, z = (_random_poses(rng, 40) for _ in range(3))
    err, _, _ = between_linearize(xi.T, xj.T, z.T, jacobians=False)
    unit = gtsam.noiseModel.Unit.Create(3)
    for k in range(40):
        f = gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(*z[k]), unit)
        v = gtsam.Values()
        v.insert(1, gtsam.Pose2(*xi[k]))
        v.insert(2, gtsam.Pose2(*xj[k]))
        np.testing.assert_allclose(err[:, k], f.unwhitenedError(v), atol=1e-9)


def test_prior_error_is_gtsams():
    import gtsam  # a `test` extra: a missing install fails, never skips
    rng = np.random.default_rng(2)
    x, z = _random_poses(rng, 30), _random_poses(rng, 30)
    err, _ = prior_linearize(x.T, z.T, jacobians=False)
    unit = gtsam.noiseModel.Unit.Create(3)
    for k in range(30):
        f = gtsam.PriorFactorPose2(1, gtsam.Pose2(*z[k]), unit)
        v = gtsam.Values()
        v.insert(1, gtsam.Pose2(*x[k]))
        np.testing.assert_allclose(err[:, k], f.unwhitenedError(v), atol=1e-9)


def test_log_differs_from_simple_subtraction_for_large_angle_errors():
    # Documented choice: the SE(2) log, not (rotated difference, wrapped angle).
    xi, xj, z = np.zeros((3, 1)), np.array([[2.0], [1.0], [1.5]]), np.zeros((3, 1))
    err, _, _ = between_linearize(xi, xj, z, jacobians=False)
    assert abs(err[0, 0] - 2.0) > 0.1


@pytest.mark.parametrize("spread", [np.pi, 1e-6])  # generic and the small-angle series
def test_jacobians_match_finite_differences(spread):
    rng = np.random.default_rng(3)
    m = 25
    xi, z = _random_poses(rng, m), _random_poses(rng, m)
    xj = _random_poses(rng, m)
    # keep the error angle away from the +-pi cut, and near zero for the series case
    xj[:, 2] = xi[:, 2] + z[:, 2] + rng.uniform(-spread, spread, m) * 0.9
    _, a_jac, b_jac = between_linearize(xi.T, xj.T, z.T)
    _, p_jac = prior_linearize(xj.T, z.T)
    h = 1e-6
    for c in range(3):
        d = np.zeros((m, 3))
        d[:, c] = h
        num_a = (between_linearize((xi + d).T, xj.T, z.T, False)[0]
                 - between_linearize((xi - d).T, xj.T, z.T, False)[0]) / (2 * h)
        num_b = (between_linearize(xi.T, (xj + d).T, z.T, False)[0]
                 - between_linearize(xi.T, (xj - d).T, z.T, False)[0]) / (2 * h)
        num_p = (prior_linearize((xj + d).T, z.T, False)[0]
                 - prior_linearize((xj - d).T, z.T, False)[0]) / (2 * h)
        np.testing.assert_allclose(a_jac[:, c], num_a, atol=1e-6)
        np.testing.assert_allclose(b_jac[:, c], num_b, atol=1e-6)
        np.testing.assert_allclose(p_jac[:, c], num_p, atol=1e-6)
