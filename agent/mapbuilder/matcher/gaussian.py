"""A Gaussian on a relative pose ``(x, y, theta)``: log density and bounds over boxes.

The matcher's posterior is ``likelihood x prior``; both the exhaustive surface and the
branch-and-bound search need the prior's log density, and branch and bound also needs an upper
bound of it over a box of translations at one angle (see :meth:`max_log_over_box`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.geometry import wrap_angle


@dataclass(frozen=True)
class PosePrior:
    """Mean ``(3,)`` and covariance ``(3, 3)`` of the source's pose in the target's frame.

    ``covariance=None`` is a flat prior: only its mean matters (the search window's centre).
    ``source`` says where it came from ("path", "graph", "poses", "none") for reports.
    """

    mean: NDArray[np.float64]
    covariance: NDArray[np.float64] | None = None
    source: str = "none"

    def __post_init__(self) -> None:
        m = np.asarray(self.mean, dtype=np.float64)
        if m.shape != (3,) or not np.isfinite(m).all():
            raise ValueError(f"prior mean must be a finite (3,) pose, got {self.mean!r}")
        object.__setattr__(self, "mean", m)
        if self.covariance is not None:
            c = np.asarray(self.covariance, dtype=np.float64)
            if c.shape != (3, 3) or not np.isfinite(c).all():
                raise ValueError("prior covariance must be a finite 3x3 matrix")
            c = 0.5 * (c + c.T)
            if np.linalg.eigvalsh(c).min() <= 0:
                raise ValueError("prior covariance must be positive definite")
            object.__setattr__(self, "covariance", c)

    @property
    def flat(self) -> bool:
        return self.covariance is None

    def information(self) -> NDArray[np.float64]:
        return self._information.copy()

    @cached_property
    def _information(self) -> NDArray[np.float64]:
        if self.covariance is None:
            return np.zeros((3, 3))
        return np.linalg.inv(self.covariance)

    @cached_property
    def _box_terms(self) -> tuple[float, NDArray[np.float64]]:
        """``lambda_min(A)`` and ``A^-1 b`` of the information's translation block ``A`` and
        cross column ``b`` (computed once; branch and bound asks thousands of times)."""
        lam = self._information
        a, b = lam[:2, :2], lam[:2, 2]
        return float(np.linalg.eigvalsh(a).min()), np.linalg.solve(a, b)

    def log_density(self, poses: ArrayLike) -> NDArray[np.float64]:
        """``-0.5 d^T Sigma^-1 d`` for poses ``(..., 3)`` (0 at the mean; 0 everywhere if flat)."""
        p = np.asarray(poses, dtype=np.float64)
        if self.covariance is None:
            return np.zeros(p.shape[:-1])
        d = p - self.mean
        d[..., 2] = wrap_angle(d[..., 2])
        lam = self._information
        return -0.5 * np.einsum("...i,ij,...j->...", d, lam, d)

    def max_log_over_box(self, x0: NDArray, x1: NDArray, y0: NDArray, y1: NDArray,
                         theta: NDArray) -> NDArray[np.float64]:
        """An upper bound of :meth:`log_density` over ``[x0, x1] x [y0, y1]`` at ``theta``.

        For a fixed angle offset ``dt`` the quadratic form is smallest (``dt^2 / P_tt``, the
        Schur complement) at ``dxy* = -A^-1 b dt``; elsewhere it grows at least as fast as
        ``lambda_min(A)`` times the squared distance to ``dxy*``, so using the box's distance
        to ``dxy*`` never overestimates the form, i.e. never underestimates the density.
        """
        if self.covariance is None:
            return np.zeros(np.shape(x0))
        lam_min, a_inv_b = self._box_terms
        dt = wrap_angle(np.asarray(theta, dtype=np.float64) - self.mean[2])
        star = -a_inv_b[:, None] * dt[None, ...]  # (2, ...)
        sx = self.mean[0] + star[0]
        sy = self.mean[1] + star[1]
        gx = np.maximum(np.maximum(x0 - sx, sx - x1), 0.0)
        gy = np.maximum(np.maximum(y0 - sy, sy - y1), 0.0)
        q = dt**2 / self.covariance[2, 2] + lam_min * (gx**2 + gy**2)
        return -0.5 * q
