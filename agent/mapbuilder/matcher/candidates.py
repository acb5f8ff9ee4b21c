"""Which submap pairs to try matching this cycle (paper III-D-3, first paragraph).

- On a robot: its current and most recent submaps against other submaps whose optimised
  footprints are nearby, nearest first.
- On the GCS: any pair whose optimised footprints overlap, not yet joined by a constraint, least
  recently tried first (then most overlapping), so every pair gets its turn.

Both feed :class:`agent.mapbuilder.matcher.cycle.MatchingCycle`, which spends a per-cycle time
budget on them. Footprints are the world-frame bounding boxes of each submap's known cells, so
the selection costs nothing like a match.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.spatial import overlapping_pairs
from protocol.submap import UNKNOWN, Submap, SubmapId


@dataclass(frozen=True)
class Footprint:
    """World-frame axis-aligned box ``(xmin, ymin, xmax, ymax)`` of a submap's known cells."""

    box: tuple[float, float, float, float]

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.box
        return max(x1 - x0, 0.0) * max(y1 - y0, 0.0)

    @property
    def center(self) -> NDArray[np.float64]:
        x0, y0, x1, y1 = self.box
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def overlap(self, other: Footprint) -> float:
        """Intersection area over the smaller area (1 = one box inside the other)."""
        ax0, ay0, ax1, ay1 = self.box
        bx0, by0, bx1, by1 = other.box
        w = min(ax1, bx1) - max(ax0, bx0)
        h = min(ay1, by1) - max(ay0, by0)
        if w <= 0 or h <= 0:
            return 0.0
        small = min(self.area, other.area)
        return float(w * h / small) if small > 0 else 0.0


def local_known_box(submap: Submap) -> tuple[float, float, float, float]:
    """Local-frame box of the cells that are not UNKNOWN (the whole grid if none are)."""
    known = submap.occupancy != UNKNOWN
    rows = np.flatnonzero(known.any(axis=1))
    cols = np.flatnonzero(known.any(axis=0))
    x0, y0 = submap.origin
    r = submap.resolution
    if rows.size == 0:
        h, w = submap.shape
        return x0, y0, x0 + w * r, y0 + h * r
    return (x0 + cols[0] * r, y0 + rows[0] * r, x0 + (cols[-1] + 1) * r, y0 + (rows[-1] + 1) * r)


def footprint(local_box: tuple[float, float, float, float], pose: NDArray) -> Footprint:
    """The world box of a local box moved by ``pose``."""
    x0, y0, x1, y1 = local_box
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    wx = pose[0] + c * corners[:, 0] - s * corners[:, 1]
    wy = pose[1] + s * corners[:, 0] + c * corners[:, 1]
    return Footprint((float(wx.min()), float(wy.min()), float(wx.max()), float(wy.max())))


@dataclass(frozen=True)
class CandidateOptions:
    recent: int = 3  # robot side: the current submap and this many before it
    min_overlap: float = 0.3  # footprint overlap (of the smaller box) to be worth a try
    exclude_neighbours: int = 2  # same robot: skip submaps this close in sequence (odometry)
    retry_after_s: float = 30.0  # GCS: a tried pair waits this long before another try


Pair = tuple[SubmapId, SubmapId]  # (target, source)


def _pairkey(a: Hashable, b: Hashable) -> frozenset:
    return frozenset((a, b))


class CandidateSelector:
    """Remembers when each pair was last tried; proposes the pairs to try next."""

    def __init__(self, options: CandidateOptions | None = None) -> None:
        self.options = options or CandidateOptions()
        self.last_tried: dict[frozenset, float] = {}

    def mark_tried(self, pair: Pair, now: float) -> None:
        self.last_tried[_pairkey(*pair)] = now

    def _eligible(self, a: SubmapId, b: SubmapId, joined: set[frozenset]) -> bool:
        if a == b or _pairkey(a, b) in joined:
            return False
        return not (a.robot == b.robot and abs(a.seq - b.seq) <= self.options.exclude_neighbours)

    def robot_candidates(self, robot: str, footprints: Mapping[SubmapId, Footprint],
                         joined: Iterable[frozenset] = ()) -> list[Pair]:
        """``(other, mine)`` pairs: my current and recent submaps against overlapping others,
        most overlapping first."""
        jset = set(joined)
        mine = sorted((k for k in footprints if k.robot == robot), key=lambda k: k.seq)
        mine = mine[-(self.options.recent + 1):]
        scored = []
        for m in mine:
            for other, fp in footprints.items():
                if not self._eligible(other, m, jset):
                    continue
                ov = footprints[m].overlap(fp)
                if ov >= self.options.min_overlap:
                    scored.append((-ov, other, m))
        scored.sort(key=lambda t: t[0])
        return [(o, m) for _, o, m in scored]

    def gcs_candidates(self, footprints: Mapping[SubmapId, Footprint],
                       joined: Iterable[frozenset] = (), now: float = 0.0) -> list[Pair]:
        """Overlapping, not yet joined pairs: never tried first, then least recently tried."""
        jset = set(joined)
        keys = sorted(footprints)
        if not keys:
            return []
        boxes = np.array([footprints[k].box for k in keys])
        # overlapping pairs from a spatial index, not all pairs (thousands of footprints),
        # then the eligibility rules and the order as arrays (keys are sorted, so the first of
        # a pair is the older: the target)
        ii, jj, ov = overlapping_pairs(boxes, self.options.min_overlap)
        robot = np.unique([k.robot for k in keys], return_inverse=True)[1]
        seq = np.array([k.seq for k in keys], dtype=np.int64)
        ok = ~((robot[ii] == robot[jj])
               & (np.abs(seq[ii] - seq[jj]) <= self.options.exclude_neighbours))
        if jset:
            index = {k: n for n, k in enumerate(keys)}
            codes = [index[u] * len(keys) + index[v] for u, v in
                     (sorted(p) for p in jset if len(p) == 2) if u in index and v in index]
            ok &= ~np.isin(ii * len(keys) + jj, np.array(codes, dtype=np.int64))
        ii, jj, ov = ii[ok], jj[ok], ov[ok]
        last = np.array([self.last_tried.get(_pairkey(keys[i], keys[j]), -np.inf)
                         for i, j in zip(ii.tolist(), jj.tolist(), strict=True)]
                        if self.last_tried else np.full(len(ii), -np.inf))
        due = ~(now - last < self.options.retry_after_s)
        ii, jj, ov, last = ii[due], jj[due], ov[due], last[due]
        order = np.lexsort((-ov, last))  # never tried first, then least recently; most overlap
        return [(keys[i], keys[j]) for i, j in zip(ii[order].tolist(), jj[order].tolist(),
                                                   strict=True)]
