"""SE(2) algebra against explicit homogeneous-matrix arithmetic."""

import numpy as np
import pytest

from agent import geometry as g


def random_poses(rng, n):
    return np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n),
                            rng.uniform(-np.pi, np.pi, n)])


def test_compose_matches_matrix_product():
    rng = np.random.default_rng(1)
    a, b = random_poses(rng, 200), random_poses(rng, 200)
    expected = g.from_matrix(g.to_matrix(a) @ g.to_matrix(b))
    np.testing.assert_allclose(g.compose(a, b), expected, atol=1e-9)


def test_inverse_matches_matrix_inverse_and_composes_to_identity():
    rng = np.random.default_rng(2)
    a = random_poses(rng, 200)
    np.testing.assert_allclose(g.inverse(a), g.from_matrix(np.linalg.inv(g.to_matrix(a))),
                               atol=1e-9)
    np.testing.assert_allclose(g.compose(a, g.inverse(a)), np.zeros((200, 3)), atol=1e-9)


def test_relative_is_inverse_then_compose():
    rng = np.random.default_rng(3)
    a, b = random_poses(rng, 100), random_poses(rng, 100)
    expected = g.from_matrix(np.linalg.inv(g.to_matrix(a)) @ g.to_matrix(b))
    np.testing.assert_allclose(g.relative(a, b), expected, atol=1e-9)
    np.testing.assert_allclose(g.compose(a, g.relative(a, b)), b, atol=1e-9)


def test_wrap_angle_range_and_pi():
    t = np.linspace(-20, 20, 4001)
    w = g.wrap_angle(t)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(t), atol=1e-12)
    assert g.wrap_angle(np.pi) == pytest.approx(np.pi)
    assert g.wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_broadcasting_single_pose_against_stack():
    rng = np.random.default_rng(4)
    a = random_poses(rng, 1)[0]
    b = random_poses(rng, 10)
    np.testing.assert_allclose(g.compose(a, b), g.compose(np.tile(a, (10, 1)), b), atol=1e-12)


def test_transform_points_matches_matrix():
    rng = np.random.default_rng(5)
    pose = random_poses(rng, 1)[0]
    pts = rng.uniform(-10, 10, (50, 2))
    homog = np.column_stack([pts, np.ones(50)]) @ g.to_matrix(pose).T
    np.testing.assert_allclose(g.transform_points(pose, pts), homog[:, :2], atol=1e-9)


def test_bad_shape_is_rejected():
    with pytest.raises(ValueError, match="last axis of 3"):
        g.compose(np.zeros(2), np.zeros(3))
