"""Robust kernels for match constraints (Huber, Cauchy), vectorised per edge.

A kernel replaces an edge's cost ``0.5 s^2`` (``s^2 = r^T Omega r``, the whitened squared error)
by ``rho(s)``; the optimiser uses iteratively reweighted least squares, scaling the edge's
information by ``w = rho'(s) / s`` at each linearisation. The definitions match gtsam's
``noiseModel.mEstimator.Huber`` and ``Cauchy`` so that costs compare one to one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

NONE, HUBER, CAUCHY = 0, 1, 2
_NAMES = {"huber": HUBER, "cauchy": CAUCHY}


@dataclass(frozen=True)
class RobustKernel:
    """A kernel name (``"huber"`` or ``"cauchy"``) and its width in whitened units (sigmas)."""

    name: str
    width: float = 1.0

    def __post_init__(self) -> None:
        if self.name not in _NAMES:
            raise ValueError(f"unknown robust kernel {self.name!r}; use 'huber' or 'cauchy'")
        if not (np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"robust kernel width must be positive and finite, got {self.width}")

    @property
    def code(self) -> int:
        return _NAMES[self.name]


def Huber(width: float = 1.345) -> RobustKernel:  # noqa: N802 - reads like a type, as in gtsam
    """Huber kernel: quadratic within ``width`` sigmas, linear beyond."""
    return RobustKernel("huber", width)


def Cauchy(width: float = 1.0) -> RobustKernel:  # noqa: N802
    """Cauchy kernel: ``width^2/2 log(1 + s^2/width^2)``; outliers lose almost all weight."""
    return RobustKernel("cauchy", width)


def as_kernel(robust: RobustKernel | str | None) -> RobustKernel | None:
    """Accept a kernel, a kernel name with the default width, or None."""
    if robust is None or isinstance(robust, RobustKernel):
        return robust
    if isinstance(robust, str):
        return Huber() if robust == "huber" else RobustKernel(robust)
    raise ValueError(f"robust must be None, 'huber', 'cauchy' or a RobustKernel, got {robust!r}")


def costs_and_weights(chi2: NDArray, code: NDArray, width: NDArray) -> tuple[NDArray, NDArray]:
    """Per-edge cost ``rho`` and IRLS weight for whitened squared errors ``chi2``."""
    cost = 0.5 * chi2
    weight = np.ones_like(chi2)
    if not code.any():
        return cost, weight
    s = np.sqrt(chi2)
    hub = (code == HUBER) & (s > width)
    if hub.any():
        k = width[hub]
        cost[hub] = k * s[hub] - 0.5 * k * k
        weight[hub] = k / s[hub]
    cau = code == CAUCHY
    if cau.any():
        k2 = width[cau] ** 2
        cost[cau] = 0.5 * k2 * np.log1p(chi2[cau] / k2)
        weight[cau] = 1.0 / (1.0 + chi2[cau] / k2)
    return cost, weight
