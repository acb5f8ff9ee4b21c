"""Absolute trajectory error (ATE) of estimated poses against the simulated ground truth.

Two readings of it: without alignment (the fleet frame is tied to the world by GPS, so the
estimate should already sit where the truth is), and after the one rigid SE(2) transform that
best aligns the whole fleet's estimate with the truth (the frame freedom a GPS-less map has).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, wrap_angle


def align_se2(source: NDArray, target: NDArray) -> NDArray[np.float64]:
    """The rigid transform ``T`` (x, y, theta) minimising ``sum |T(source_i) - target_i|^2``
    over matched points ``(N, 2)`` (closed-form 2D Kabsch, no scale)."""
    s = np.asarray(source, dtype=np.float64)[:, :2]
    t = np.asarray(target, dtype=np.float64)[:, :2]
    if len(s) == 0:
        return np.zeros(3)
    ms, mt = s.mean(axis=0), t.mean(axis=0)
    a, b = s - ms, t - mt
    theta = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]),
                       np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    c, sn = np.cos(theta), np.sin(theta)
    tx = mt[0] - (c * ms[0] - sn * ms[1])
    ty = mt[1] - (sn * ms[0] + c * ms[1])
    return np.array([tx, ty, theta])


@dataclass(frozen=True)
class AteResult:
    n: int
    rmse: float
    mean: float
    median: float
    max: float
    rot_rmse: float
    """Radians."""
    alignment: NDArray[np.float64]
    """The transform applied to the estimate (identity when not aligned)."""
    errors: NDArray[np.float64]

    def summary(self) -> str:
        return (f"ATE over {self.n} poses: rmse {self.rmse:.3f} m, mean {self.mean:.3f} m, "
                f"max {self.max:.3f} m, heading rmse {np.degrees(self.rot_rmse):.2f} deg")


def _result(est: NDArray, true: NDArray, align: bool) -> AteResult:
    est = np.asarray(est, dtype=np.float64).reshape(-1, 3)
    true = np.asarray(true, dtype=np.float64).reshape(-1, 3)
    if len(est) == 0:
        raise ValueError("ATE needs at least one estimated pose")
    T = align_se2(est, true) if align else np.zeros(3)
    moved = compose(T, est)
    d = np.hypot(*(moved[:, :2] - true[:, :2]).T)
    dth = wrap_angle(moved[:, 2] - true[:, 2])
    return AteResult(n=len(d), rmse=float(np.sqrt(np.mean(d ** 2))), mean=float(d.mean()),
                     median=float(np.median(d)), max=float(d.max()),
                     rot_rmse=float(np.sqrt(np.mean(dth ** 2))), alignment=T, errors=d)


def absolute_trajectory_error(stamps: NDArray, poses: NDArray,
                              truth: Callable[[NDArray], NDArray], align: bool = True
                              ) -> AteResult:
    """ATE of poses ``(N, 3)`` at ``stamps``; ``truth(stamps)`` gives the true poses (e.g.
    ``lambda t: ground_truth.pose("r1", t)``)."""
    return _result(poses, truth(np.asarray(stamps, dtype=np.float64)), align)


def fleet_ate(estimates: Mapping[str, tuple[NDArray, NDArray]], ground_truth,
              align: bool = True) -> tuple[AteResult, dict[str, AteResult]]:
    """ATE of a whole fleet under one common alignment, and each robot's share of it.

    ``estimates`` maps robot -> (stamps, poses) in the fleet frame; ``ground_truth`` is an
    ``agent.sim.GroundTruth`` (anything with ``pose(robot, stamps)``)."""
    names = sorted(estimates)
    est = [np.asarray(estimates[n][1], dtype=np.float64).reshape(-1, 3) for n in names]
    true = [ground_truth.pose(n, np.asarray(estimates[n][0], dtype=np.float64)) for n in names]
    whole = _result(np.concatenate(est), np.concatenate(true), align)
    per = {}
    for n, e, t in zip(names, est, true, strict=True):
        if len(e):
            moved = compose(whole.alignment, e)
            per[n] = replace(_result(moved, t, align=False), alignment=whole.alignment)
    return whole, per
