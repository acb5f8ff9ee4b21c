"""Moving objects of interest (people, vehicles): boxes that walk a polyline back and forth.

They appear in laser scans but are not part of the static world, so a good map must not keep
them. Their tracks are analytic, so the ground truth knows where each was at any stamp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Mover:
    """A box of ``length`` x ``width`` metres pacing ``path`` (K, 2) at ``speed``, turning back at
    the ends, after waiting ``start_delay`` seconds at the first point."""

    name: str
    path: tuple[tuple[float, float], ...]
    speed: float = 0.8
    length: float = 0.5
    width: float = 0.5
    start_delay: float = 0.0

    def positions_at(self, stamps: NDArray) -> tuple[NDArray, NDArray]:
        """Centres ``(N, 2)`` and headings ``(N,)`` at stamps."""
        pts = np.asarray(self.path, dtype=np.float64)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.r_[0.0, np.cumsum(seg)]
        total = cum[-1]
        t = np.maximum(np.asarray(stamps, dtype=np.float64) - self.start_delay, 0.0)
        if total <= 0:
            return np.repeat(pts[:1], len(t), axis=0), np.zeros(len(t))
        s = np.mod(t * self.speed, 2 * total)
        backwards = s > total
        s = np.where(backwards, 2 * total - s, s)
        xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        d = pts[i + 1] - pts[i]
        heading = np.arctan2(d[:, 1], d[:, 0]) + np.where(backwards, np.pi, 0.0)
        return xy, heading
