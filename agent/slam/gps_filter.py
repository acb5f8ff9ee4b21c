"""Which GPS fixes become ground-truth priors: quality thresholds, then innovation gates.

A fix is considered only while HDOP <= 1.5 and at least 8 satellites are seen (paper, both
configurable) and a recent compass heading exists. It is then gated against a small EKF whose
state is the alignment ``T`` from the robot's dead-reckoned chain of submaps (the composition of
its odometry constraints) to the fleet frame: the fix predicted by ``T (+) chain pose`` must lie
within a chi-square gate of what was measured, with the alignment's uncertainty growing per metre
travelled because the chain drifts. Multipath outliers (metres off while HDOP still looks good)
fail the gate; an alignment that rejects many fixes in a row has lost track and re-initialises.

The filter starts only after ``init_fixes`` fixes agree with each other, so one bad first fix
cannot anchor it. Positions are UTM minus the fleet datum, so floats keep millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, inverse, wrap_angle
from agent.sensors import Compass, GpsFix
from agent.slam.options import GpsOptions


def _compose_jacobian_left(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """d compose(a, b) / d a."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([[1.0, 0.0, -s * b[0] - c * b[1]], [0.0, 1.0, c * b[0] - s * b[1]],
                     [0.0, 0.0, 1.0]])


@dataclass(slots=True)
class GpsDecision:
    """The outcome of one fix: ``accepted`` with the measured robot pose in the fleet frame and
    its covariance, or a ``reason`` why not."""

    accepted: bool
    reason: str = ""
    pose: NDArray[np.float64] | None = None
    covariance: NDArray[np.float64] | None = None


@dataclass(slots=True)
class GpsCounters:
    """Why fixes were used or not, for logs and benchmarks."""

    accepted: int = 0
    no_fix: int = 0
    quality: int = 0
    no_compass: int = 0
    gated: int = 0
    initialising: int = 0
    reinitialised: int = 0
    by_reason: dict = field(default_factory=dict)


class GpsFilter:
    """Quality thresholds and innovation gates for GPS + compass fixes."""

    def __init__(self, datum: tuple[float, float], options: GpsOptions | None = None) -> None:
        if len(datum) != 2 or not all(np.isfinite(datum)):
            raise ValueError(f"fleet datum must be two finite UTM numbers, got {datum!r}")
        self.options = options or GpsOptions()
        self.datum = (float(datum[0]), float(datum[1]))
        self.T: NDArray[np.float64] | None = None
        self.Pa = np.zeros((3, 3))
        self.counters = GpsCounters()
        self._compass: Compass | None = None
        self._candidates: list[NDArray[np.float64]] = []
        self._candidate_cov = np.eye(3)
        self._rejects_in_row = 0
        self._travel_at_update = 0.0

    def on_compass(self, reading: Compass) -> None:
        if np.isfinite(reading.heading):
            self._compass = reading

    def measurement(self, fix: GpsFix) -> tuple[NDArray[np.float64], NDArray[np.float64]] | str:
        """The fix as a robot pose in the fleet frame with covariance, or why it is unusable."""
        o = self.options
        if not fix.fix or not (np.isfinite(fix.easting) and np.isfinite(fix.northing)):
            return "no_fix"
        if not (fix.hdop <= o.max_hdop and fix.satellites >= o.min_satellites):
            return "quality"
        cmp = self._compass
        if cmp is None or abs(fix.stamp - cmp.stamp) > o.max_compass_age:
            return "no_compass"
        sig = fix.hdop * o.sigma_per_hdop
        z = np.array([fix.easting - self.datum[0], fix.northing - self.datum[1],
                      float(wrap_angle(cmp.heading))])
        return z, np.diag([sig**2, sig**2, o.compass_sigma**2])

    def on_fix(self, fix: GpsFix, chain_pose: NDArray[np.float64], travelled: float) -> GpsDecision:
        """Judge a fix taken with the robot at ``chain_pose`` (dead-reckoned chain frame) after
        ``travelled`` metres in total."""
        o = self.options
        m = self.measurement(fix)
        if isinstance(m, str):
            setattr(self.counters, m, getattr(self.counters, m) + 1)
            return GpsDecision(False, m)
        z, r = m
        chain_pose = np.asarray(chain_pose, dtype=np.float64)
        inv_c = inverse(chain_pose)
        if self.T is None:
            return self._initialise(z, r, inv_c, travelled)

        d = max(travelled - self._travel_at_update, 0.0)
        self.Pa = self.Pa + np.diag([(o.drift_per_metre * d) ** 2] * 2
                                    + [(o.drift_per_metre * d) ** 2])
        self._travel_at_update = travelled
        pred = compose(self.T, chain_pose)
        h = _compose_jacobian_left(self.T, chain_pose)
        s = h @ self.Pa @ h.T + r
        y = z - pred
        y[2] = wrap_angle(y[2])
        chi_pos = float(y[:2] @ np.linalg.solve(s[:2, :2], y[:2]))
        chi_head = float(y[2] ** 2 / s[2, 2])
        if chi_pos > o.gate_chi2 or chi_head > o.heading_gate_chi2:
            self.counters.gated += 1
            self._rejects_in_row += 1
            if self._rejects_in_row >= 2 * o.init_fixes + 2:
                self.T, self._candidates = None, []
                self.counters.reinitialised += 1
            return GpsDecision(False, "gated")
        self._rejects_in_row = 0
        k = self.Pa @ h.T @ np.linalg.inv(s)
        self.T = self.T + k @ y
        self.T[2] = wrap_angle(self.T[2])
        self.Pa = (np.eye(3) - k @ h) @ self.Pa
        self.counters.accepted += 1
        return GpsDecision(True, "", z, r)

    def _initialise(
        self, z: NDArray[np.float64], r: NDArray[np.float64], inv_c: NDArray[np.float64],
        travelled: float,
    ) -> GpsDecision:
        """Collect alignment candidates until ``init_fixes`` agree; the agreeing fixes count."""
        o = self.options
        cand = compose(z, inv_c)
        j = _compose_jacobian_left(z, inv_c)
        cov = j @ r @ j.T
        self._candidates.append(cand)
        self._candidates = self._candidates[-o.init_fixes:]
        self._candidate_cov = cov
        self.counters.initialising += 1
        if len(self._candidates) < o.init_fixes:
            return GpsDecision(False, "initialising")
        c = np.stack(self._candidates)
        mean_xy = c[:, :2].mean(axis=0)
        mean_th = float(np.arctan2(np.sin(c[:, 2]).mean(), np.cos(c[:, 2]).mean()))
        dxy = c[:, :2] - mean_xy
        chi = np.einsum("ni,ij,nj->n", dxy, np.linalg.inv(cov[:2, :2]), dxy)
        dth = wrap_angle(c[:, 2] - mean_th)
        if np.any(chi > o.gate_chi2) or np.any(dth**2 / cov[2, 2] > o.heading_gate_chi2):
            return GpsDecision(False, "initialising")
        self.T = np.array([mean_xy[0], mean_xy[1], mean_th])
        self.Pa = cov / len(c)
        self._travel_at_update = travelled
        self._rejects_in_row = 0
        self.counters.accepted += 1
        return GpsDecision(True, "", z, r)


def origin_prior(
    robot_pose: NDArray[np.float64], robot_cov: NDArray[np.float64], local_pose: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A submap origin's fleet-frame pose and information from a measured robot pose and the
    robot's pose in that submap: ``origin = robot (+) inverse(local)``."""
    u = inverse(np.asarray(local_pose, dtype=np.float64))
    z = compose(robot_pose, u)
    j = _compose_jacobian_left(robot_pose, u)
    cov = j @ robot_cov @ j.T
    return z, np.linalg.inv(cov)
