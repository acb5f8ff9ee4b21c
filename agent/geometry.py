"""SE(2) pose algebra, vectorised over arrays of poses.

A pose is ``(x, y, theta)`` in metres and radians with theta wrapped to (-pi, pi]. Every function
accepts a single pose of shape ``(3,)`` or a stack of shape ``(..., 3)`` and broadcasts like
NumPy, so the optimiser, matcher and front-end can work on thousands of poses without Python
loops. A constraint between submaps i and j measures ``relative(x_i, x_j) = inverse(x_i) (+) x_j``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * np.pi


def wrap_angle(theta: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to (-pi, pi]; pi stays pi and -pi becomes pi."""
    t = np.asarray(theta, dtype=np.float64)
    return np.pi - np.mod(np.pi - t, TWO_PI)


def _split(p: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    a = np.asarray(p, dtype=np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"pose arrays need a last axis of 3 (x, y, theta), got shape {a.shape}")
    return a[..., 0], a[..., 1], a[..., 2]


def compose(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """``a (+) b``: the pose b, given in the frame of a, expressed in a's parent frame."""
    ax, ay, at = _split(a)
    bx, by, bt = _split(b)
    c, s = np.cos(at), np.sin(at)
    return np.stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt)], axis=-1)


def inverse(a: ArrayLike) -> NDArray[np.float64]:
    """The pose whose composition with ``a`` is the identity."""
    x, y, t = _split(a)
    c, s = np.cos(t), np.sin(t)
    return np.stack([-c * x - s * y, s * x - c * y, wrap_angle(-t)], axis=-1)


def relative(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """``inverse(a) (+) b``: the pose of b in the frame of a (the measurement of an edge a->b)."""
    ax, ay, at = _split(a)
    bx, by, bt = _split(b)
    c, s = np.cos(at), np.sin(at)
    dx, dy = bx - ax, by - ay
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(bt - at)], axis=-1)


def transform_points(pose: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Map points ``(N, 2)`` given in the frame of ``pose`` (shape ``(3,)``) to the parent frame."""
    x, y, t = _split(pose)
    pts = np.asarray(points, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    out = np.empty(np.broadcast_shapes(pts.shape, (2,)), dtype=np.float64)
    out[..., 0] = x + c * pts[..., 0] - s * pts[..., 1]
    out[..., 1] = y + s * pts[..., 0] + c * pts[..., 1]
    return out


def to_matrix(p: ArrayLike) -> NDArray[np.float64]:
    """Homogeneous 3x3 matrices ``(..., 3, 3)`` of poses ``(..., 3)``."""
    x, y, t = _split(p)
    c, s = np.cos(t), np.sin(t)
    m = np.zeros(np.shape(x) + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, x
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, y
    m[..., 2, 2] = 1.0
    return m


def from_matrix(m: ArrayLike) -> NDArray[np.float64]:
    """Poses ``(..., 3)`` of homogeneous matrices ``(..., 3, 3)``."""
    a = np.asarray(m, dtype=np.float64)
    return np.stack([a[..., 0, 2], a[..., 1, 2], np.arctan2(a[..., 1, 0], a[..., 0, 0])], axis=-1)

