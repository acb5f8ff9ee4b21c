"""A search window sized by the uncertainty of the relative pose it searches.

A loop closure after a long excursion finds the revisited place metres from where the drifted
estimate puts it; the fixed window (+-5 m, +-30 deg) then searches the wrong ground and the loop
stays open while the drift grows. ``uncertainty_window`` widens the window to ``sigmas`` standard
deviations of the relative pose's covariance (the largest translation axis, and the heading),
never below the base window and never beyond ``cap``; the angle steps keep the base window's
spacing. Pure computation: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.options import SearchWindow


@dataclass(frozen=True)
class UncertaintyWindowOptions:
    """``sigmas``: standard deviations of the relative pose the window spans; ``cap``: the
    widest window it may open (also bounds the cost of one search)."""

    sigmas: float = 3.0
    cap: SearchWindow = field(default_factory=lambda: SearchWindow(
        half_x_m=12.0, half_y_m=12.0, half_theta_deg=60.0, angles=17))

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigmas) and self.sigmas > 0):
            raise ValueError(f"UncertaintyWindowOptions.sigmas must be > 0, got {self.sigmas}")


def uncertainty_window(base: SearchWindow, covariance: NDArray[np.float64],
                       options: UncertaintyWindowOptions) -> SearchWindow:
    """``base`` widened to ``options.sigmas`` standard deviations of ``covariance`` (3x3 over
    x, y, theta; a non-finite or indefinite one gives the cap), clipped to ``options.cap``."""
    cap = options.cap
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (3, 3) or not np.isfinite(cov).all():
        sigma_m, sigma_deg = math.inf, math.inf
    else:
        ev = np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))
        sigma_m = math.sqrt(ev.max()) if ev.min() >= 0 else math.inf
        sigma_deg = math.degrees(math.sqrt(cov[2, 2])) if cov[2, 2] >= 0 else math.inf
    k = options.sigmas
    half_x = min(max(base.half_x_m, k * sigma_m), max(cap.half_x_m, base.half_x_m))
    half_y = min(max(base.half_y_m, k * sigma_m), max(cap.half_y_m, base.half_y_m))
    half_t = min(max(base.half_theta_deg, k * sigma_deg),
                 max(cap.half_theta_deg, base.half_theta_deg))
    if base.angles > 1 and base.half_theta_deg > 0:
        step = 2 * base.half_theta_deg / (base.angles - 1)
        angles = max(base.angles, int(math.ceil(2 * half_t / step)) + 1)
    else:
        angles = base.angles
    return SearchWindow(half_x_m=half_x, half_y_m=half_y, half_theta_deg=half_t, angles=angles)
