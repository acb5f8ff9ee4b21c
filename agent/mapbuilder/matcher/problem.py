"""A correlation problem: source points pre-moved per hypothesis transform, integer offsets apart.

Every hypothesis is ``(cx + ox_t + i*res, cy + oy_t + j*res, theta_t)`` for a transform ``t``
(an angle, possibly with a sub-cell shift ``(ox_t, oy_t)``) and whole-cell offsets ``i, j`` in
``[-half, +half]``. Rotating and shifting the points is done once per transform, on the host;
after that a hypothesis only adds ``(i, j)`` to integer cell indices, which is why the
exhaustive kernel, its NumPy reference and the branch-and-bound search read exactly the same
cells and agree exactly.

The likelihood is padded with zeros so every lookup is in bounds: a point whose base cell lies
more than ``half`` cells outside the target can never land on it, so it is dropped for that
transform, and the rest stay within ``2*half`` (plus ``extra``) cells of the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.likelihood import LIKELIHOOD_MAX, LikelihoodGrid


@dataclass(frozen=True)
class CorrelationProblem:
    """Everything a correlator needs, as arrays.

    - ``padded``: uint8 likelihood with ``pad_y`` rows and ``pad_x`` columns of zeros added on
      each side (``extra`` more on the high sides for kernels that read blocks past the window).
    - ``rows``, ``cols``: per transform ``t``, the padded row/column of each point at offset
      ``i = -half_x, j = -half_y`` (the window's first cell); a hypothesis ``(t, j, i)`` reads
      ``padded[rows + j, cols + i]`` with ``i in [0, nx)``, ``j in [0, ny)``.
    - ``offsets``: ``rows[t]`` is ``rows_flat[offsets[t]:offsets[t+1]]`` (same for cols).
    - ``transforms``: ``(T, 3)`` of ``(ox, oy, theta)``; ``center``: ``(cx, cy)``.
    - ``n_points``: the source's point count (the score's denominator, the same for every
      transform even when some points are dropped as unreachable).
    """

    padded: NDArray[np.uint8]
    rows_flat: NDArray[np.int32]
    cols_flat: NDArray[np.int32]
    offsets: NDArray[np.int64]
    transforms: NDArray[np.float64]
    center: tuple[float, float]
    half_x: int
    half_y: int
    resolution: float
    n_points: int
    pad_x: int
    pad_y: int

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(T, ny, nx)``: the correlation surface's shape."""
        return (len(self.transforms), 2 * self.half_y + 1, 2 * self.half_x + 1)

    @property
    def hypotheses(self) -> int:
        t, ny, nx = self.shape
        return t * ny * nx

    def points_of(self, t: int) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
        a, b = self.offsets[t], self.offsets[t + 1]
        return self.rows_flat[a:b], self.cols_flat[a:b]

    def poses(self) -> NDArray[np.float64]:
        """``(T, ny, nx, 3)`` relative poses (source in target frame) of every hypothesis."""
        t, ny, nx = self.shape
        i = (np.arange(nx) - self.half_x) * self.resolution
        j = (np.arange(ny) - self.half_y) * self.resolution
        out = np.empty((t, ny, nx, 3))
        out[..., 0] = self.center[0] + self.transforms[:, 0, None, None] + i[None, None, :]
        out[..., 1] = self.center[1] + self.transforms[:, 1, None, None] + j[None, :, None]
        out[..., 2] = self.transforms[:, 2, None, None]
        return out

    def pose_of(self, t: int, j: int, i: int) -> NDArray[np.float64]:
        ox, oy, th = self.transforms[t]
        return np.array([self.center[0] + ox + (i - self.half_x) * self.resolution,
                         self.center[1] + oy + (j - self.half_y) * self.resolution, th])

    def score_scale(self) -> float:
        """Multiply an integer sum by this to get the mean likelihood per point in [0, 1]."""
        return 1.0 / (LIKELIHOOD_MAX * max(self.n_points, 1))


def build_problem(points: NDArray[np.float64], likelihood: LikelihoodGrid,
                  center: tuple[float, float], transforms: NDArray[np.float64],
                  half_x: int, half_y: int, extra: int = 32) -> CorrelationProblem:
    """Pre-move ``points`` (source-local, ``(N, 2)``) by every transform into the padded grid."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
        raise ValueError(f"source points must be a finite (N, 2) array, got shape {pts.shape}")
    tr = np.asarray(transforms, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(tr).all() or not np.isfinite(center).all():
        raise ValueError("search centre and transforms must be finite")
    if half_x < 0 or half_y < 0:
        raise ValueError(f"window half sizes must be >= 0, got {half_x}, {half_y}")
    res = likelihood.resolution
    h, w = likelihood.values.shape
    pad_x, pad_y = 2 * half_x + 1, 2 * half_y + 1
    padded = np.zeros((h + 2 * pad_y + extra, w + 2 * pad_x + extra), dtype=np.uint8)
    padded[pad_y:pad_y + h, pad_x:pad_x + w] = likelihood.values

    c, s = np.cos(tr[:, 2]), np.sin(tr[:, 2])
    # (T, N) target-local coordinates at the window's centre offset (i = j = 0)
    qx = c[:, None] * pts[None, :, 0] - s[:, None] * pts[None, :, 1] + center[0] + tr[:, 0, None]
    qy = s[:, None] * pts[None, :, 0] + c[:, None] * pts[None, :, 1] + center[1] + tr[:, 1, None]
    col0 = np.floor((qx - likelihood.origin[0]) / res).astype(np.int64)
    row0 = np.floor((qy - likelihood.origin[1]) / res).astype(np.int64)
    reach = ((col0 >= -half_x) & (col0 < w + half_x) & (row0 >= -half_y) & (row0 < h + half_y))
    counts = reach.sum(axis=1)
    offsets = np.zeros(len(tr) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    # first window cell is (i, j) = (-half_x, -half_y); padded index adds (pad_x, pad_y)
    cols = (col0 - half_x + pad_x)[reach].astype(np.int32)
    rows = (row0 - half_y + pad_y)[reach].astype(np.int32)
    return CorrelationProblem(padded=padded, rows_flat=rows, cols_flat=cols, offsets=offsets,
                              transforms=tr, center=(float(center[0]), float(center[1])),
                              half_x=half_x, half_y=half_y, resolution=res,
                              n_points=len(pts), pad_x=pad_x, pad_y=pad_y)
