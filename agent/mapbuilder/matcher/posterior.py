"""Posterior over a correlation surface: its mean, covariance and the corridor penalty.

The matching likelihood of a hypothesis is ``exp(score / temperature)``; times the prior it is
the posterior (paper figure 4, right). Its mean and covariance become the constraint. The ratio
of the smallest to the largest eigenvalue of the translation covariance says how constrained
the geometry is: near 1 for a corner-rich scene, near 0 along a corridor, and it scales the
score so self-similar matches are penalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.geometry import wrap_angle


@dataclass(frozen=True)
class PosteriorStats:
    mean: NDArray[np.float64]
    covariance: NDArray[np.float64]
    mode: NDArray[np.float64]
    mass_at_mode: float


def posterior_stats(poses: NDArray[np.float64], log_post: NDArray[np.float64]) -> PosteriorStats:
    """Weighted mean and covariance of hypothesis ``poses (..., 3)`` under ``exp(log_post)``.

    Angles are averaged as offsets from the mode, so a window across +-pi stays correct.
    """
    p = poses.reshape(-1, 3)
    lp = log_post.reshape(-1)
    if not np.isfinite(lp).any():
        raise ValueError("posterior has no finite value")
    k = int(np.nanargmax(lp))
    w = np.exp(lp - lp[k])
    w[~np.isfinite(w)] = 0.0
    w /= w.sum()
    mode = p[k].copy()
    d = p - mode
    d[:, 2] = wrap_angle(d[:, 2])
    mu = w @ d
    dc = d - mu
    cov = (dc * w[:, None]).T @ dc
    mean = mode + mu
    mean[2] = float(wrap_angle(mean[2]))
    return PosteriorStats(mean=mean, covariance=0.5 * (cov + cov.T), mode=mode,
                          mass_at_mode=float(w[k]))


def eigen_ratio(translation_cov: NDArray[np.float64]) -> float:
    """Smallest over largest eigenvalue of a 2x2 covariance (1 = round, 0 = a line)."""
    ev = np.linalg.eigvalsh(0.5 * (translation_cov + translation_cov.T))
    return float(max(ev[0], 0.0) / ev[1]) if ev[1] > 0 else 1.0


def floor_covariance(cov: NDArray[np.float64], floor_m: float,
                     floor_rad: float) -> NDArray[np.float64]:
    """Add the discretisation noise the surface cannot show (grid cells, angle steps)."""
    return cov + np.diag([floor_m**2, floor_m**2, floor_rad**2])
