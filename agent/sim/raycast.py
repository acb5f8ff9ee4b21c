"""Vectorised 2D ray casting of many laser scans against line segments at once.

Rather than marching every beam, each (scan, segment) pair is projected into the scan's polar
frame: a segment covers a contiguous run of beam indices, and along each of those beams its range
has a closed form. Expanding the pairs into (scan, beam, range) triples and taking the minimum per
(scan, beam) is a z-buffer in polar coordinates; the work is proportional to the beams a segment
covers, not to segments x beams. A coarse spatial hash keeps only the segments within the range of
each scan. No Python loop runs over beams or segments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class BeamPattern:
    """Scanner geometry: ``count`` beams from ``angle_min`` in steps of ``increment``."""

    angle_min: float
    increment: float
    count: int
    range_max: float

    @property
    def full_circle(self) -> int:
        """Beam indices per full turn (720 for 0.5 degree steps)."""
        return int(round(2 * np.pi / self.increment))


class SegmentIndex:
    """Static segments bucketed on a square grid of ``cell`` metres; each bucket lists every
    segment that comes within ``reach`` of any point of the bucket (CSR layout)."""

    def __init__(self, segments: NDArray, width: float, height: float, reach: float,
                 cell: float = 8.0) -> None:
        self.segments = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
        self.cell = cell
        self.nx = max(int(np.ceil(width / cell)), 1)
        self.ny = max(int(np.ceil(height / cell)), 1)
        centres_x = (np.arange(self.nx) + 0.5) * cell
        centres_y = (np.arange(self.ny) + 0.5) * cell
        cx, cy = np.meshgrid(centres_x, centres_y)
        centres = np.stack([cx.ravel(), cy.ravel()], axis=-1)
        radius = reach + cell * np.sqrt(0.5)
        ptr = [0]
        idx: list[NDArray] = []
        # One vectorised distance computation per bucket row keeps memory bounded on big worlds.
        for row in range(self.ny):
            c = centres[row * self.nx:(row + 1) * self.nx]
            d = point_segment_distance(c[:, None, :], self.segments[None, :, :])
            near = d <= radius
            for k in range(self.nx):
                hits = np.flatnonzero(near[k])
                idx.append(hits)
                ptr.append(ptr[-1] + len(hits))
        self.ptr = np.asarray(ptr, dtype=np.int64)
        self.idx = np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)

    def candidates(self, xy: NDArray) -> tuple[NDArray, NDArray]:
        """For query points ``(S, 2)``: ``(owner, segment)`` index pairs of nearby segments."""
        col = np.clip((xy[:, 0] / self.cell).astype(np.int64), 0, self.nx - 1)
        row = np.clip((xy[:, 1] / self.cell).astype(np.int64), 0, self.ny - 1)
        bucket = row * self.nx + col
        start, stop = self.ptr[bucket], self.ptr[bucket + 1]
        counts = stop - start
        owner = np.repeat(np.arange(len(xy)), counts)
        offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        return owner, self.idx[np.repeat(start, counts) + offset]


def point_segment_distance(p: NDArray, seg: NDArray) -> NDArray[np.float64]:
    """Distance from points ``(..., 2)`` to segments ``(..., 4)`` (broadcasting)."""
    ax, ay = seg[..., 0], seg[..., 1]
    ex, ey = seg[..., 2] - ax, seg[..., 3] - ay
    px, py = p[..., 0] - ax, p[..., 1] - ay
    ee = ex * ex + ey * ey
    t = np.clip((px * ex + py * ey) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    return np.hypot(px - t * ex, py - t * ey)


def cast(poses: NDArray, pattern: BeamPattern, owner: NDArray, segments: NDArray,
         ) -> NDArray[np.float64]:
    """Ranges ``(S, count)`` of S scans taken from sensor ``poses`` (S, 3).

    ``owner[i]`` is the scan that segment row ``segments[i]`` (x0, y0, x1, y1, world frame) is
    tested against; a segment may appear for several scans. Beams that hit nothing read ``inf``.
    """
    n_scans, n = len(poses), pattern.count
    out = np.full(n_scans * n, np.inf)
    if len(owner) == 0:
        return out.reshape(n_scans, n)
    p = poses[owner]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    # Endpoints in the sensor frame.
    dx0, dy0 = segments[:, 0] - p[:, 0], segments[:, 1] - p[:, 1]
    dx1, dy1 = segments[:, 2] - p[:, 0], segments[:, 3] - p[:, 1]
    ax, ay = c * dx0 + s * dy0, -s * dx0 + c * dy0
    bx, by = c * dx1 + s * dy1, -s * dx1 + c * dy1
    a0, a1 = np.arctan2(ay, ax), np.arctan2(by, bx)
    span = np.mod(a1 - a0 + np.pi, 2 * np.pi) - np.pi
    start = np.where(span >= 0, a0, a1)
    span = np.abs(span)
    full = pattern.full_circle
    rel = (start - pattern.angle_min) / pattern.increment
    k0 = np.ceil(rel - 1e-9).astype(np.int64)
    k1 = np.floor(rel + span / pattern.increment + 1e-9).astype(np.int64)
    counts = np.maximum(k1 - k0 + 1, 0)
    # A segment whose line passes through the sensor is seen edge-on: a zero-thickness wall
    # has no face to hit (and the range formula would divide 0 by 0). Drop it.
    ex, ey = bx - ax, by - ay
    line_distance = np.abs(ax * ey - ay * ex) / np.maximum(np.hypot(ex, ey), 1e-12)
    counts[(span > np.pi - 1e-6) | (line_distance < 1e-6)] = 0
    keep = counts > 0
    if not keep.any():
        return out.reshape(n_scans, n)
    counts, k0 = counts[keep], k0[keep]
    ax, ay = ax[keep], ay[keep]
    ex, ey = ex[keep], ey[keep]
    numer = ax * ey - ay * ex
    scan = owner[keep]
    pair = np.repeat(np.arange(len(counts)), counts)
    k = k0[pair] + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    k %= full
    inside = k < n
    pair, k = pair[inside], k[inside]
    ang = pattern.angle_min + pattern.increment * np.arange(full)
    ux, uy = np.cos(ang), np.sin(ang)
    denom = ux[k] * ey[pair] - uy[k] * ex[pair]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = numer[pair] / denom
    r = np.where(r > 0, r, np.inf)
    np.minimum.at(out, scan[pair] * n + k, r)
    return out.reshape(n_scans, n)


def box_segments(centres: NDArray, headings: NDArray, length: float,
                 width: float) -> NDArray[np.float64]:
    """The four sides ``(N, 4, 4)`` of oriented rectangles (robots, vehicles, people)."""
    hl, hw = length / 2.0, width / 2.0
    corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    wx = centres[:, 0:1] + c * corners[:, 0] - s * corners[:, 1]
    wy = centres[:, 1:2] + s * corners[:, 0] + c * corners[:, 1]
    nxt = [1, 2, 3, 0]
    return np.stack([wx, wy, wx[:, nxt], wy[:, nxt]], axis=-1)


def cast_naive(pose: NDArray, pattern: BeamPattern, segments: NDArray) -> NDArray[np.float64]:
    """Reference: one Python loop iteration per beam and per segment. Only for tests and the
    benchmark's baseline; never use it on a hot path."""
    out = np.full(pattern.count, np.inf)
    x, y, th = (float(v) for v in pose)
    for k in range(pattern.count):
        a = th + pattern.angle_min + k * pattern.increment
        ux, uy = np.cos(a), np.sin(a)
        best = np.inf
        for x0, y0, x1, y1 in segments:
            ex, ey = x1 - x0, y1 - y0
            denom = ux * ey - uy * ex
            if abs(denom) < 1e-12:
                continue
            wx, wy = x0 - x, y0 - y
            r = (wx * ey - wy * ex) / denom
            t = (wx * uy - wy * ux) / denom
            if r > 0 and 0.0 <= t <= 1.0 and r < best:
                best = r
        out[k] = best
    return out
