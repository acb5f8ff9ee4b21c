"""Options of the submap matcher: one frozen dataclass per stage, defaults from the paper.

The paper (section III-D-3) searches +-5 m in x and y and +-30 degrees in 9 angle steps; the
translation step is the grid's own 10 cm cell, so the correlation works on whole cells and the
GPU kernel and the NumPy reference agree exactly (integer sums of uint8 likelihoods).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from protocol.submap import OCCUPIED_THRESHOLD


@dataclass(frozen=True)
class SearchWindow:
    """The hypotheses of one search: ``(2*half_x+1) x (2*half_y+1)`` cells times the angles.

    ``half_x_m``/``half_y_m`` are rounded to whole cells of the target grid; ``angles`` is the
    count of angle steps spread evenly over ``[-half_theta, +half_theta]`` (one step means the
    centre angle only).
    """

    half_x_m: float = 5.0
    half_y_m: float = 5.0
    half_theta_deg: float = 30.0
    angles: int = 9

    def __post_init__(self) -> None:
        for name in ("half_x_m", "half_y_m", "half_theta_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SearchWindow.{name} must be finite and >= 0, got {v}")
        if self.angles < 1:
            raise ValueError(f"SearchWindow.angles must be >= 1, got {self.angles}")

    def angle_offsets(self) -> list[float]:
        """Angle offsets in radians from the window's centre angle."""
        if self.angles == 1:
            return [0.0]
        h = math.radians(self.half_theta_deg)
        return [-h + 2 * h * k / (self.angles - 1) for k in range(self.angles)]

    def half_cells(self, resolution: float) -> tuple[int, int]:
        return (int(round(self.half_x_m / resolution)), int(round(self.half_y_m / resolution)))


@dataclass(frozen=True)
class MatcherOptions:
    """Everything the matcher can be tuned by; one profile for every environment.

    - ``window``: the coarse search (paper defaults).
    - ``blur_sigma_m``: width of the Gaussian that turns the target's occupied cells into a
      match likelihood for the coarse search; wide enough that the 7.5-degree angle steps still
      find the basin of the true pose.
    - ``refine_sigma_m``, ``refine_half_theta_deg``, ``refine_angle_step_deg``,
      ``refine_half_cells``: the fine search around the coarse best (the coarse angle steps
      leave the coarse translation up to ~0.5 m off, hence +-6 cells).
    - ``posterior_half_cells``, ``posterior_half_theta_deg``: the small surface around the
      refined best (fine angles times half-cell shifts) whose posterior mean and covariance
      give the constraint to a few centimetres and a fraction of a degree.
    - ``survey_half_m``: translations surveyed at the refined angle to measure how constrained
      the match is (a corridor gives a long ridge here).
    - ``score_temperature``: score units per e-fold of likelihood (log L = score / T).
    - ``method``: "auto" = exhaustive on a real GPU (full surface, figure 4), else branch and
      bound (same optimum; on lavapipe it is far faster than the kernel).
    - ``min_score``: least corridor-penalised score for a match to be proposed at all.
    - ``ambiguity_radius_m``, ``ambiguity_nats``: a match is not proposed when the translation
      survey holds a distinct second mode (beyond the radius) within this many nats of the
      best: repeated structure, where either mode could be the truth.
    - ``min_points``: sources with fewer occupied cells are not matched (nothing to align).
    """

    window: SearchWindow = field(default_factory=SearchWindow)
    occupied_threshold: int = OCCUPIED_THRESHOLD
    blur_sigma_m: float = 0.25
    refine_sigma_m: float = 0.10
    refine_half_theta_deg: float = 4.5
    refine_angle_step_deg: float = 0.25
    refine_half_cells: int = 6
    posterior_half_cells: int = 2
    posterior_half_theta_deg: float = 0.75
    survey_half_m: float = 1.5
    score_temperature: float = 0.01
    method: Literal["auto", "exhaustive", "branch_bound"] = "auto"
    use_gpu: bool = True
    min_score: float = 0.07
    ambiguity_radius_m: float = 0.3
    ambiguity_nats: float = 3.0
    min_points: int = 50
    max_points: int = 20000
    covariance_floor_m: float = 0.05
    covariance_floor_deg: float = 0.25

    def __post_init__(self) -> None:
        positive = ("blur_sigma_m", "refine_sigma_m", "refine_angle_step_deg",
                    "score_temperature", "covariance_floor_m", "covariance_floor_deg")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MatcherOptions.{name} must be finite and > 0, got {v}")
        if not 0 <= self.occupied_threshold <= 254:
            raise ValueError(f"MatcherOptions.occupied_threshold must be in [0, 254], got "
                             f"{self.occupied_threshold}")
        if self.method not in ("auto", "exhaustive", "branch_bound"):
            raise ValueError(f"MatcherOptions.method must be auto, exhaustive or branch_bound, "
                             f"got {self.method!r}")
        if min(self.refine_half_cells, self.posterior_half_cells, self.survey_half_m,
               self.refine_half_theta_deg, self.posterior_half_theta_deg) < 0:
            raise ValueError("MatcherOptions refine/survey extents must be >= 0")
