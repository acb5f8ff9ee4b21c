"""A simulated world: 2D wall geometry plus the ground-truth rasters derived from it.

The world is authored as line segments (walls, fences, barriers, box sides) because exact
segments make ray casting both exact and fast; the rasters (occupancy at 10 cm, terrain
elevation, vertical cost, GPS-denied mask) are derived from that geometry once, so the metrics
compare a map against the very geometry the laser saw. Frame: x east, y north, metres, origin at
the lower-left corner of the world; the fleet datum gives that corner's UTM coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

RESOLUTION = 0.1
"""Ground-truth raster cell size (m), the same as a submap's."""

TERRAIN_RESOLUTION = 0.2
"""Elevation raster cell size (m); terrain is smooth, so a coarser grid keeps memory small."""


@dataclass(frozen=True, slots=True)
class Ramp:
    """A rectangle whose ground rises linearly by ``height`` along +x (axis 0) or +y (axis 1)."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float
    axis: int = 0


@dataclass(frozen=True, slots=True)
class RoughPatch:
    """A rectangle of uneven ground: smooth random bumps with this amplitude (m)."""

    x0: float
    y0: float
    x1: float
    y1: float
    amplitude: float


@dataclass(frozen=True, slots=True)
class InterferenceZone:
    """A disc where the magnetometer is deflected by up to ``deflection`` rad (at the centre)."""

    x: float
    y: float
    radius: float
    deflection: float


@dataclass
class World:
    """Static geometry and its ground-truth rasters (built by :meth:`build`)."""

    width: float
    height: float
    segments: NDArray[np.float64]
    """``(M, 4)`` wall segments ``x0, y0, x1, y1``; every wall is a thin double-sided line."""
    indoor: list[NDArray[np.float64]] = field(default_factory=list)
    """GPS-denied polygons, each ``(K, 2)`` vertices."""
    ramps: list[Ramp] = field(default_factory=list)
    rough: list[RoughPatch] = field(default_factory=list)
    interference: list[InterferenceZone] = field(default_factory=list)
    seed: int = 0
    # Derived rasters (set by build()); rows grow with y, like a Submap.
    occupancy: NDArray[np.uint8] | None = None
    """``(H, W)`` 255 where a wall passes through the 10 cm cell, else 0."""
    elevation: NDArray[np.float32] | None = None
    """``(He, We)`` ground height (m) at TERRAIN_RESOLUTION."""
    vertical: NDArray[np.uint8] | None = None
    """``(H, W)`` vertical cost 0..255 from slope and roughness (the submap B channel's truth)."""
    indoor_mask: NDArray[np.bool_] | None = None
    """``(He, We)`` True where GPS has no fix."""
    features: NDArray[np.float64] | None = None
    """``(F, 2)`` distinct map features (wall corners, free wall ends, posts)."""

    resolution: float = RESOLUTION
    terrain_resolution: float = TERRAIN_RESOLUTION

    def build(self) -> World:
        """Derive every raster from the geometry; returns self for chaining."""
        self.segments = np.asarray(self.segments, dtype=np.float64).reshape(-1, 4)
        self.occupancy = rasterise_segments(self.segments, self.width, self.height,
                                            self.resolution)
        self.elevation = self._elevation()
        self.vertical = self._vertical_cost()
        self.indoor_mask = self._indoor_mask()
        self.features = extract_features(self.segments)
        return self

    # ------------------------------------------------------------------ terrain
    def _terrain_grid(self) -> tuple[NDArray, NDArray]:
        r = self.terrain_resolution
        xs = (np.arange(int(np.ceil(self.width / r))) + 0.5) * r
        ys = (np.arange(int(np.ceil(self.height / r))) + 0.5) * r
        return xs, ys

    def _elevation(self) -> NDArray[np.float32]:
        xs, ys = self._terrain_grid()
        z = np.zeros((len(ys), len(xs)), dtype=np.float32)
        r = self.terrain_resolution
        for ramp in self.ramps:
            i0, i1 = _index_range(ramp.y0, ramp.y1, r, len(ys))
            j0, j1 = _index_range(ramp.x0, ramp.x1, r, len(xs))
            if ramp.axis == 0:
                frac = (xs[j0:j1] - ramp.x0) / max(ramp.x1 - ramp.x0, 1e-9)
                z[i0:i1, j0:j1] += (ramp.height * frac)[None, :].astype(np.float32)
            else:
                frac = (ys[i0:i1] - ramp.y0) / max(ramp.y1 - ramp.y0, 1e-9)
                z[i0:i1, j0:j1] += (ramp.height * frac)[:, None].astype(np.float32)
        rng = np.random.default_rng(self.seed + 7919)
        for patch in self.rough:
            i0, i1 = _index_range(patch.y0, patch.y1, r, len(ys))
            j0, j1 = _index_range(patch.x0, patch.x1, r, len(xs))
            if i1 <= i0 or j1 <= j0:
                continue
            bumps = ndimage.gaussian_filter(rng.standard_normal((i1 - i0, j1 - j0)), 2.0)
            bumps *= patch.amplitude / max(float(np.abs(bumps).max()), 1e-9)
            z[i0:i1, j0:j1] += bumps.astype(np.float32)
        return z

    def _vertical_cost(self) -> NDArray[np.uint8]:
        """Cost from the terrain slope (rad): 0 on flat ground, 255 at 0.35 rad (20 deg) or
        more, upsampled to the 10 cm occupancy grid."""
        gy, gx = np.gradient(self.elevation.astype(np.float64), self.terrain_resolution)
        slope = np.arctan(np.hypot(gx, gy))
        cost = np.clip(slope / 0.35 * 255.0, 0, 255).astype(np.uint8)
        h, w = self.occupancy.shape
        factor = self.terrain_resolution / self.resolution
        if abs(factor - round(factor)) < 1e-9:
            f = int(round(factor))
            up = np.repeat(np.repeat(cost, f, axis=0), f, axis=1)
            if up.shape[0] >= h and up.shape[1] >= w:
                return np.ascontiguousarray(up[:h, :w])
        rows = np.minimum((np.arange(h) / factor).astype(np.int64), cost.shape[0] - 1)
        cols = np.minimum((np.arange(w) / factor).astype(np.int64), cost.shape[1] - 1)
        return cost[np.ix_(rows, cols)]

    def _indoor_mask(self) -> NDArray[np.bool_]:
        """Crossing test per polygon, only over the grid points inside its bounding box (a
        city has hundreds of small buildings; testing every point against each would not end)."""
        xs, ys = self._terrain_grid()
        mask = np.zeros((len(ys), len(xs)), dtype=bool)
        r = self.terrain_resolution
        for poly in self.indoor:
            p = np.asarray(poly, dtype=np.float64)
            j0, j1 = _index_range(p[:, 0].min(), p[:, 0].max(), r, len(xs))
            i0, i1 = _index_range(p[:, 1].min(), p[:, 1].max(), r, len(ys))
            if i1 <= i0 or j1 <= j0:
                continue
            gx, gy = np.meshgrid(xs[j0:j1], ys[i0:i1])
            inside = points_in_polygon(np.stack([gx.ravel(), gy.ravel()], axis=-1), p)
            mask[i0:i1, j0:j1] |= inside.reshape(gx.shape)
        return mask

    # ------------------------------------------------------------------ lookups
    def terrain_index(self, xy: NDArray) -> tuple[NDArray, NDArray]:
        """Row and column of the terrain-raster cell under points ``(..., 2)`` (clipped)."""
        r = self.terrain_resolution
        h, w = self.elevation.shape
        col = np.clip((xy[..., 0] / r).astype(np.int64), 0, w - 1)
        row = np.clip((xy[..., 1] / r).astype(np.int64), 0, h - 1)
        return row, col

    def elevation_at(self, xy: NDArray) -> NDArray[np.float64]:
        """Ground height at points ``(..., 2)`` (bilinear, so slopes are smooth for the IMU)."""
        r = self.terrain_resolution
        z = self.elevation
        h, w = z.shape
        fx = np.clip(np.asarray(xy[..., 0]) / r - 0.5, 0, w - 1.000001)
        fy = np.clip(np.asarray(xy[..., 1]) / r - 0.5, 0, h - 1.000001)
        x0, y0 = fx.astype(np.int64), fy.astype(np.int64)
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        ax, ay = fx - x0, fy - y0
        top = z[y0, x0] * (1 - ax) + z[y0, x1] * ax
        bottom = z[y1, x0] * (1 - ax) + z[y1, x1] * ax
        return (top * (1 - ay) + bottom * ay).astype(np.float64)

    def vertical_at(self, xy: NDArray) -> NDArray[np.float64]:
        """Vertical cost in 0..1 at points ``(..., 2)``."""
        h, w = self.vertical.shape
        col = np.clip((xy[..., 0] / self.resolution).astype(np.int64), 0, w - 1)
        row = np.clip((xy[..., 1] / self.resolution).astype(np.int64), 0, h - 1)
        return self.vertical[row, col] / 255.0

    def is_indoor(self, xy: NDArray) -> NDArray[np.bool_]:
        row, col = self.terrain_index(xy)
        return self.indoor_mask[row, col]

    def compass_deflection(self, xy: NDArray) -> NDArray[np.float64]:
        """Heading error (rad) that the interference zones add at points ``(..., 2)``: full at
        the centre, fading linearly to zero at the zone's edge."""
        out = np.zeros(np.shape(xy)[:-1])
        for zone in self.interference:
            d = np.hypot(xy[..., 0] - zone.x, xy[..., 1] - zone.y)
            out += zone.deflection * np.clip(1.0 - d / zone.radius, 0.0, 1.0)
        return out

    def clearance(self) -> NDArray[np.float64]:
        """Distance (m) from every 10 cm cell centre to the nearest wall cell."""
        return ndimage.distance_transform_edt(self.occupancy == 0) * self.resolution

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape


def _index_range(a: float, b: float, res: float, n: int) -> tuple[int, int]:
    return int(np.clip(np.floor(a / res), 0, n)), int(np.clip(np.ceil(b / res), 0, n))


def rasterise_segments(segments: NDArray, width: float, height: float,
                       resolution: float) -> NDArray[np.uint8]:
    """Mark every cell a segment passes through (sampled at a quarter cell, vectorised)."""
    h, w = int(np.ceil(height / resolution)), int(np.ceil(width / resolution))
    grid = np.zeros((h, w), dtype=np.uint8)
    if len(segments) == 0:
        return grid
    seg = np.asarray(segments, dtype=np.float64)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    steps = np.maximum(np.ceil(length / (resolution * 0.25)).astype(np.int64), 1) + 1
    owner = np.repeat(np.arange(len(seg)), steps)
    start = np.cumsum(steps) - steps
    t = (np.arange(steps.sum()) - start[owner]) / (steps[owner] - 1).clip(min=1)
    x = seg[owner, 0] + t * (seg[owner, 2] - seg[owner, 0])
    y = seg[owner, 1] + t * (seg[owner, 3] - seg[owner, 1])
    col = np.clip((x / resolution).astype(np.int64), 0, w - 1)
    row = np.clip((y / resolution).astype(np.int64), 0, h - 1)
    grid[row, col] = 255
    return grid


def points_in_polygon(points: NDArray, polygon: NDArray) -> NDArray[np.bool_]:
    """Even-odd crossing test of points ``(N, 2)`` against one polygon ``(K, 2)``."""
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = poly[:, 0][None, :], poly[:, 1][None, :]
    x1, y1 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < xi)).sum(axis=1) % 2 == 1


def extract_features(segments: NDArray, merge: float = 0.3,
                     spacing: float = 2.0) -> NDArray[np.float64]:
    """Distinct point features for the mean-linear-error metric: segment endpoints (wall
    corners, door jambs, free wall ends, post corners), merged within ``merge`` metres and thinned
    to at most one per ``spacing`` x ``spacing`` cell (so features are spread over the map and
    each is a distinct place, not a cluster of corners of one box)."""
    if len(segments) == 0:
        return np.zeros((0, 2))
    pts = np.concatenate([segments[:, :2], segments[:, 2:]], axis=0)
    key = np.round(pts / merge).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    pts = pts[np.sort(first)]
    # Greedy thinning on a coarse hash: keep a point only if no kept point lies within spacing.
    cell = np.floor(pts / spacing).astype(np.int64)
    _, keep_idx = np.unique(cell, axis=0, return_index=True)
    return pts[np.sort(keep_idx)]
