"""The relations metric of Kümmerle et al. 2009 ("On measuring the accuracy of SLAM algorithms").

A relations file lists pairs of laser timestamps with the true relative pose between the robot
at those two instants (``t1 t2 x y z roll pitch yaw``; 2D logs use x, y, yaw). A SLAM result is
scored by comparing its own relative pose for each pair: the error of a relation is
``e = inverse(delta_true) (+) delta_estimated``; the translational error is ``|e_xy|`` and the
rotational error ``|e_theta|``. The metric reports their mean and standard deviation (as in the
published tables), plus the squared-error means the paper also gives.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.geometry import relative


@dataclass(frozen=True)
class Relations:
    t1: NDArray[np.float64]
    t2: NDArray[np.float64]
    delta: NDArray[np.float64]
    """``(M, 3)`` true pose of the robot at t2 in its frame at t1."""

    def __len__(self) -> int:
        return len(self.t1)


def read_relations(path: str | Path) -> Relations:
    """Parse a relations file; raises ValueError naming the line and why on a bad one."""
    path = Path(path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{number}: expected 8 fields "
                             f"(t1 t2 x y z roll pitch yaw), got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: not a number: {exc}") from exc
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"{path}:{number}: non-finite value")
        rows.append(vals)
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return Relations(t1=a[:, 0], t2=a[:, 1], delta=a[:, [2, 3, 7]])


@dataclass(frozen=True)
class RelationsResult:
    n: int
    """Relations scored."""
    unmatched: int
    """Relations skipped because a stamp had no estimated pose within the tolerance."""
    trans_mean: float
    trans_std: float
    rot_mean: float
    """Radians."""
    rot_std: float
    trans_sq_mean: float
    rot_sq_mean: float
    trans_errors: NDArray[np.float64]
    rot_errors: NDArray[np.float64]

    @property
    def rot_mean_deg(self) -> float:
        return float(np.degrees(self.rot_mean))

    @property
    def rot_std_deg(self) -> float:
        return float(np.degrees(self.rot_std))

    def summary(self) -> str:
        return (f"{self.n} relations ({self.unmatched} unmatched): translational "
                f"{self.trans_mean:.4f} +- {self.trans_std:.4f} m, rotational "
                f"{self.rot_mean_deg:.3f} +- {self.rot_std_deg:.3f} deg")


def match_stamps(stamps: NDArray, queries: NDArray, tolerance: float) -> NDArray[np.int64]:
    """Index of the nearest of ``stamps`` (sorted) for each query, or -1 if none is within
    ``tolerance`` seconds."""
    stamps = np.asarray(stamps, dtype=np.float64)
    q = np.asarray(queries, dtype=np.float64)
    if len(stamps) == 0:
        return np.full(len(q), -1, dtype=np.int64)
    i = np.clip(np.searchsorted(stamps, q), 1, max(len(stamps) - 1, 1))
    lo = np.maximum(i - 1, 0)
    pick = np.where(np.abs(stamps[lo] - q) <= np.abs(stamps[i] - q), lo, i)
    return np.where(np.abs(stamps[pick] - q) <= tolerance, pick, -1)


def relations_error(stamps: NDArray, poses: NDArray, relations: Relations,
                    tolerance: float = 1e-3) -> RelationsResult:
    """Score estimated poses ``(N, 3)`` at scan ``stamps`` (N,) against ``relations``.

    Any global frame works: only relative poses enter. Stamps are matched within ``tolerance``
    seconds (1 ms, as every relation stamp is a laser stamp of its log)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if len(stamps) != len(poses):
        raise ValueError(f"relations_error: {len(stamps)} stamps but {len(poses)} poses")
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    i1 = match_stamps(stamps, relations.t1, tolerance)
    i2 = match_stamps(stamps, relations.t2, tolerance)
    ok = (i1 >= 0) & (i2 >= 0)
    est = relative(poses[i1[ok]], poses[i2[ok]])
    err = relative(relations.delta[ok], est)
    trans = np.hypot(err[:, 0], err[:, 1])
    rot = np.abs(err[:, 2])
    n = int(ok.sum())

    def stat(f, a):
        return float(f(a)) if len(a) else float("nan")

    return RelationsResult(n=n, unmatched=int((~ok).sum()), trans_mean=stat(np.mean, trans),
                           trans_std=stat(np.std, trans), rot_mean=stat(np.mean, rot),
                           rot_std=stat(np.std, rot), trans_sq_mean=stat(np.mean, trans ** 2),
                           rot_sq_mean=stat(np.mean, rot ** 2), trans_errors=trans,
                           rot_errors=rot)
