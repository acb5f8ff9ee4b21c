"""A submap's 10 cm log-odds occupancy grid with vectorised free-space ray casting.

The grid lives in the submap's local frame. It is allocated once when the submap opens, large
enough for every scan the submap can take (laser range plus the closing distance), and cropped
to the observed bounding box only when it is rendered, so integration never reallocates.

Besides log-odds, each cell counts its hits and misses. Log-odds alone let a cell that was hit
a few times by a passing person stay occupied for a long while (the clamp makes it sticky); the
hit ratio says "seen through far more often than seen" and keeps such cells out of the static
map. Within one scan a cell takes at most one hit or one miss, and a hit wins, as in
Cartographer's probability-grid updates, so many beams crossing the cells near the robot do not
outvote the wall they end on.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.slam.options import GridOptions
from protocol.submap import FREE, OCCUPIED, UNKNOWN, Submap, SubmapId


class LogOddsGrid:
    """Occupancy evidence of one submap; ``insert_scan`` integrates, ``render`` makes a Submap."""

    def __init__(self, half_extent: float, options: GridOptions | None = None) -> None:
        if not (half_extent > 0 and np.isfinite(half_extent)):
            raise ValueError(f"grid half extent must be positive, got {half_extent}")
        self.options = options or GridOptions()
        res = self.options.resolution
        self.size = int(np.ceil(2 * half_extent / res))
        self.origin = np.array([-self.size * res / 2, -self.size * res / 2])
        n = self.size * self.size
        self.log_odds = np.zeros(n, dtype=np.float32)
        self.hits = np.zeros(n, dtype=np.uint16)
        self.misses = np.zeros(n, dtype=np.uint16)
        self.vertical = np.zeros(n, dtype=np.uint8)
        self._flag = np.zeros(n, dtype=bool)  # scratch for once-per-scan de-duplication
        self._bbox = [self.size, self.size, -1, -1]  # row0, col0, row1, col1 of observed cells
        self.scans = 0

    # ------------------------------------------------------------------ indexing
    def cells_of(self, points: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """Flat cell indices of local points ``(N, 2)`` and whether each falls inside the grid
        (indices of points outside are meaningless)."""
        inv = 1.0 / self.options.resolution
        u = (points[:, 0] - self.origin[0]) * inv
        v = (points[:, 1] - self.origin[1]) * inv
        inside = (u >= 0) & (u < self.size) & (v >= 0) & (v < self.size)
        return v.astype(np.int64) * self.size + u.astype(np.int64), inside

    def occupied_mask(self) -> NDArray[np.bool_]:
        """Flat mask of the cells that count as static obstacles now."""
        o = self.options
        seen = self.hits.astype(np.float32)
        total = seen + self.misses
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(total > 0, seen / np.maximum(total, 1), 0.0)
        return (self.log_odds > o.occupied_log_odds) & (ratio >= o.min_hit_ratio)

    def is_occupied_at(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each local point ``(N, 2)`` lies in a cell that counts as an obstacle."""
        idx, inside = self.cells_of(points)
        out = np.zeros(len(points), dtype=bool)
        i = idx[inside]
        o = self.options
        h = self.hits[i].astype(np.float32)
        ratio = h / np.maximum(h + self.misses[i], 1)
        out[inside] = (self.log_odds[i] > o.occupied_log_odds) & (ratio >= o.min_hit_ratio)
        return out

    def is_seen_through(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each local point lies in a cell that beams have mostly passed through (at
        least two misses and a hit ratio below ``min_hit_ratio``): a moving thing's trace.
        Points outside the grid or in unobserved cells are not."""
        idx, inside = self.cells_of(points)
        out = np.zeros(len(points), dtype=bool)
        i = idx[inside]
        h = self.hits[i].astype(np.float32)
        m = self.misses[i].astype(np.float32)
        out[inside] = (m >= 2) & (h < self.options.min_hit_ratio * (h + m))
        return out

    # ------------------------------------------------------------------ integration
    def insert_scan(
        self,
        sensor_xy: NDArray[np.float64],
        directions: NDArray[np.float64],
        free_length: NDArray[np.float64],
        hit_points: NDArray[np.float64],
    ) -> None:
        """Integrate one scan, everything in the submap's local frame.

        ``directions`` ``(B, 2)`` are unit beam directions from ``sensor_xy``; each beam is free
        for ``free_length[b]`` metres (already shortened before hits, capped at max range, and
        zero for beams to ignore). ``hit_points`` ``(H, 2)`` are the endpoints that count as
        obstacles (moving things already removed by the caller).
        """
        o = self.options
        res = o.resolution
        step = res  # one sample per cell length: a ray may skip a corner it only grazes
        n_steps = np.ceil(np.clip(free_length, 0.0, o.max_range) / step).astype(np.int64)
        total = int(n_steps.sum())
        miss_cells = np.zeros(0, dtype=np.int64)
        if total:
            beam = np.repeat(np.arange(len(n_steps)), n_steps)
            starts = np.cumsum(n_steps) - n_steps
            t = (np.arange(total) - np.repeat(starts, n_steps)) * (step / res)
            inv = 1.0 / res
            u = t * directions[beam, 0] + (sensor_xy[0] - self.origin[0]) * inv
            v = t * directions[beam, 1] + (sensor_xy[1] - self.origin[1]) * inv
            inside = (u >= 0) & (u < self.size) & (v >= 0) & (v < self.size)
            miss_cells = (v[inside].astype(np.int64) * self.size
                          + u[inside].astype(np.int64))
        hit_cells = np.zeros(0, dtype=np.int64)
        if len(hit_points):
            idx, inside = self.cells_of(hit_points)
            hit_cells = idx[inside]

        flag = self._flag
        flag[miss_cells] = True
        flag[hit_cells] = False
        misses = np.flatnonzero(flag) if len(miss_cells) else miss_cells
        flag[misses] = False
        flag[hit_cells] = True
        hits = np.flatnonzero(flag) if len(hit_cells) else hit_cells
        flag[hits] = False

        lo = self.log_odds
        if len(misses):
            lo[misses] = np.maximum(lo[misses] + o.miss_log_odds, o.min_log_odds)
            self.misses[misses] = np.minimum(self.misses[misses].astype(np.int32) + 1, 65535)
        if len(hits):
            lo[hits] = np.minimum(lo[hits] + o.hit_log_odds, o.max_log_odds)
            self.hits[hits] = np.minimum(self.hits[hits].astype(np.int32) + 1, 65535)
        touched = np.concatenate([misses, hits])
        if len(touched):
            self._grow_bbox(touched)
        self.scans += 1

    def insert_vertical(self, points: NDArray[np.float64], cost: NDArray[np.uint8]) -> None:
        """Write vertical costs at local points ``(N, 2)``; the latest observation wins, so a
        cell re-seen from a better viewpoint is corrected."""
        idx, inside = self.cells_of(points)
        if inside.any():
            self.vertical[idx[inside]] = cost[inside]
            self._grow_bbox(idx[inside])

    def _grow_bbox(self, cells: NDArray[np.int64]) -> None:
        rows, cols = np.divmod(cells, self.size)
        b = self._bbox
        b[0], b[1] = min(b[0], int(rows.min())), min(b[1], int(cols.min()))
        b[2], b[3] = max(b[2], int(rows.max())), max(b[3], int(cols.max()))

    # ------------------------------------------------------------------ output
    def render(self, submap_id: SubmapId, stamp: float, closed: bool, revision: int) -> Submap:
        """The observed part of the grid as a ``Submap``: R in three levels (0 free, 128 unknown,
        255 occupied) and B the vertical cost, cropped to the observed bounding box."""
        o = self.options
        r0, c0, r1, c1 = self._bbox
        if r1 < 0:  # nothing observed yet: a one-cell unknown grid at the origin
            r0 = c0 = r1 = c1 = self.size // 2
        m = o.crop_margin
        r0, c0 = max(r0 - m, 0), max(c0 - m, 0)
        r1, c1 = min(r1 + m, self.size - 1), min(c1 + m, self.size - 1)
        shape = (self.size, self.size)
        sl = (slice(r0, r1 + 1), slice(c0, c1 + 1))
        lo = self.log_odds.reshape(shape)[sl]
        occ = self.occupied_mask().reshape(shape)[sl]
        r = np.full(lo.shape, UNKNOWN, dtype=np.uint8)
        r[lo < o.free_log_odds] = FREE
        r[occ] = OCCUPIED
        b = self.vertical.reshape(shape)[sl].copy()
        res = o.resolution
        origin = (float(self.origin[0] + c0 * res), float(self.origin[1] + r0 * res))
        return Submap(
            id=submap_id, resolution=res, origin=origin, occupancy=r, vertical=b,
            stamp=stamp, closed=closed, revision=revision,
        )


def vertical_cost(
    distances: NDArray[np.float64], heights: NDArray[np.float64], options: GridOptions
) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
    """Per-segment vertical cost of a terrain profile: the segment's slope against
    ``slope_max``, at segment midpoints (a kerb between two close samples is a steep segment).

    Returns the midpoints' distances ahead and their uint8 costs. Non-finite samples break the
    profile: segments touching them are dropped.
    """
    d = np.asarray(distances, dtype=np.float64)
    h = np.asarray(heights, dtype=np.float64)
    if d.shape != h.shape or d.ndim != 1:
        raise ValueError(f"terrain profile distances {d.shape} and heights {h.shape} differ")
    if len(d) < 2:
        return np.zeros(0), np.zeros(0, dtype=np.uint8)
    dd, dh = np.diff(d), np.abs(np.diff(h))
    ok = np.isfinite(dd) & np.isfinite(dh) & (dd > 1e-6)
    slope = np.arctan2(dh[ok], dd[ok])
    cost = slope / options.slope_max
    mid = 0.5 * (d[:-1] + d[1:])[ok]
    return mid, np.round(np.clip(cost, 0.0, 1.0) * 255).astype(np.uint8)
