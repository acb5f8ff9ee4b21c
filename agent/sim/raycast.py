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
         ) -> NDArray[np.float32]:
    """Ranges ``(S, count)`` (float32: micrometre precision, what a scan carries) of S scans
    taken from sensor ``poses`` (S, 3).

    ``owner[i]`` is the scan that segment row ``segments[i]`` (x0, y0, x1, y1, world frame) is
    tested against; a segment may appear for several scans. Beams that hit nothing read ``inf``.
    """
    n_scans, n = len(poses), pattern.count
    out = np.full(n_scans * n, np.inf, dtype=np.float32)
    if len(owner) == 0:
        return out.reshape(n_scans, n)
    p = poses[owner]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    # Endpoints in the sensor frame.
    dx0, dy0 = segments[:, 0] - p[:, 0], segments[:, 1] - p[:, 1]
    dx1, dy1 = segments[:, 2] - p[:, 0], segments[:, 3] - p[:, 1]
    ax, ay = c * dx0 + s * dy0, -s * dx0 + c * dy0
    bx, by = c * dx1 + s * dy1, -s * dx1 + c * dy1
    ex, ey = bx - ax, by - ay
    # Drop segments out of range, and segments whose line passes through the sensor (seen
    # edge-on, a zero-thickness wall has no face to hit and the range would be 0 / 0).
    ee = np.maximum(ex * ex + ey * ey, 1e-24)
    t = np.clip(-(ax * ex + ay * ey) / ee, 0.0, 1.0)
    near = np.hypot(ax + t * ex, ay + t * ey) < pattern.range_max
    numer = ax * ey - ay * ex
    near &= np.abs(numer) > 1e-6 * np.sqrt(ee)
    a0, a1 = np.arctan2(ay, ax), np.arctan2(by, bx)
    span = np.mod(a1 - a0 + np.pi, 2 * np.pi) - np.pi
    start = np.where(span >= 0, a0, a1)
    span = np.abs(span)
    full = pattern.full_circle
    rel = (start - pattern.angle_min) / pattern.increment
    first = np.ceil(rel - 1e-9).astype(np.int64)
    last = np.floor(rel + span / pattern.increment + 1e-9).astype(np.int64)
    # Beam indices live on a circle of `full`; only 0..n-1 exist. A segment's run [a, b]
    # (a normalised to 0..full-1, b - a < full / 2) meets the fan in at most two pieces:
    # [a, min(b, n-1)] when a < n, and [0, b - full] when the run wraps past the back.
    shift = np.floor_divide(first, full) * full
    a, b = first - shift, last - shift
    ok = near & (last >= first)
    p1 = ok & (a < n)
    p2 = ok & (b >= full)
    piece_pair = np.concatenate([np.flatnonzero(p1), np.flatnonzero(p2)])
    piece_start = np.concatenate([a[p1], np.zeros(int(p2.sum()), dtype=np.int64)])
    piece_stop = np.concatenate([np.minimum(b[p1], n - 1), np.minimum(b[p2] - full, n - 1)])
    counts = piece_stop - piece_start + 1
    if len(counts) == 0 or counts.sum() == 0:
        return out.reshape(n_scans, n)
    # Expand pieces to (pair, beam) elements: beam = start + position within the piece.
    offsets = np.cumsum(counts) - counts
    pair = np.repeat(piece_pair, counts)
    k = np.arange(counts.sum(), dtype=np.int64) + np.repeat(piece_start - offsets, counts)
    ang = pattern.angle_min + pattern.increment * np.arange(n)
    ux, uy = np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)
    denom = ux[k] * ey.astype(np.float32)[pair] - uy[k] * ex.astype(np.float32)[pair]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = numer.astype(np.float32)[pair] / denom
    r[~(r > 0)] = np.inf
    np.minimum.at(out, owner[pair] * n + k, r)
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
