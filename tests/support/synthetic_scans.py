"""Realistic test submaps without a simulator: ray casting into a ground-truth raster.

Used by the matcher's tests and benchmark so they can be built from first principles: a world
raster of buildings, walls, posts and corridors; a laser (270 degrees, 20 m) swept along a short
path; hits become occupied cells and the beams before them free cells, in the submap frame of
the path's first pose. All vectorised over beams and samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, relative
from protocol.submap import FREE, OCCUPIED, UNKNOWN, Submap, SubmapId


@dataclass(frozen=True)
class World:
    """A boolean obstacle raster; ``grid[row, col]`` covers ``x = col*res``, ``y = row*res``."""

    grid: NDArray[np.bool_]
    resolution: float

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.grid.shape
        return w * self.resolution, h * self.resolution

    def occupied(self, x: NDArray, y: NDArray) -> NDArray[np.bool_]:
        h, w = self.grid.shape
        c = np.floor(x / self.resolution).astype(np.int64)
        r = np.floor(y / self.resolution).astype(np.int64)
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        out = np.ones(np.shape(x), dtype=bool)  # outside the world counts as a wall
        out[inside] = self.grid[r[inside], c[inside]]
        return out


def _box(g: NDArray[np.bool_], res: float, x0: float, y0: float, x1: float, y1: float,
         hollow: bool = False, thick: float = 0.2) -> None:
    c0, c1 = int(x0 / res), int(x1 / res)
    r0, r1 = int(y0 / res), int(y1 / res)
    if hollow:
        t = max(1, int(thick / res))
        g[r0:r1, c0:c0 + t] = True
        g[r0:r1, c1 - t:c1] = True
        g[r0:r0 + t, c0:c1] = True
        g[r1 - t:r1, c0:c1] = True
    else:
        g[r0:r1, c0:c1] = True


def make_world(seed: int = 0, size_m: tuple[float, float] = (120.0, 100.0),
               resolution: float = 0.05) -> World:
    """An urban-like world: a perimeter wall, irregular buildings, fences, posts, a corridor."""
    rng = np.random.default_rng(seed)
    w, h = int(size_m[0] / resolution), int(size_m[1] / resolution)
    g = np.zeros((h, w), dtype=bool)
    _box(g, resolution, 0.5, 0.5, size_m[0] - 0.5, size_m[1] - 0.5, hollow=True, thick=0.4)
    # buildings on a jittered block grid, leaving streets between them
    for bx in np.arange(8.0, size_m[0] - 14.0, 18.0):
        for by in np.arange(8.0, size_m[1] - 14.0, 17.0):
            if rng.random() < 0.15:
                continue
            x0 = bx + rng.uniform(0, 3)
            y0 = by + rng.uniform(0, 3)
            ww, hh = rng.uniform(5, 10), rng.uniform(4, 9)
            _box(g, resolution, x0, y0, x0 + ww, y0 + hh)
            # an annex makes the outline non-rectangular
            ax = x0 + rng.uniform(0, ww - 2)
            _box(g, resolution, ax, y0 + hh, ax + rng.uniform(1, 3), y0 + hh + rng.uniform(1, 2.5))
    # posts and small clutter (bins, cars) in the streets
    for _ in range(int(0.02 * size_m[0] * size_m[1])):
        x, y = rng.uniform(2, size_m[0] - 2), rng.uniform(2, size_m[1] - 2)
        s = rng.uniform(0.15, 1.2)
        _box(g, resolution, x, y, x + s, y + rng.uniform(0.15, 0.8))
    # fences: long thin segments with gaps
    for _ in range(6):
        x, y = rng.uniform(5, size_m[0] - 25), rng.uniform(5, size_m[1] - 5)
        for k in range(8):
            if rng.random() < 0.7:
                _box(g, resolution, x + 2.5 * k, y, x + 2.5 * k + 2.0, y + 0.1)
    return World(grid=g, resolution=resolution)


def make_corridor_world(length_m: float = 80.0, width_m: float = 3.0,
                        resolution: float = 0.05) -> World:
    """A long featureless corridor: the case the corridor penalty exists for."""
    h = int((width_m + 4.0) / resolution)
    w = int(length_m / resolution)
    g = np.zeros((h, w), dtype=bool)
    t = max(1, int(0.2 / resolution))
    lo = int(2.0 / resolution)
    hi = int((2.0 + width_m) / resolution)
    g[lo - t:lo, :] = True
    g[hi:hi + t, :] = True
    return World(grid=g, resolution=resolution)


@dataclass(frozen=True)
class Laser:
    fov_deg: float = 270.0
    beams: int = 541
    max_range: float = 20.0
    step: float = 0.05
    noise_m: float = 0.02


def cast(world: World, poses: NDArray[np.float64], laser: Laser,
         rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Ranges ``(S, B)`` of scans from ``poses (S, 3)`` (world frame) and a hit mask."""
    half = np.radians(laser.fov_deg) / 2
    ang = np.linspace(-half, half, laser.beams)
    r = np.arange(laser.step, laser.max_range + laser.step, laser.step)
    th = poses[:, 2, None] + ang[None, :]
    x = poses[:, 0, None, None] + np.cos(th)[..., None] * r[None, None, :]
    y = poses[:, 1, None, None] + np.sin(th)[..., None] * r[None, None, :]
    occ = world.occupied(x, y)
    hit = occ.any(axis=-1)
    first = np.argmax(occ, axis=-1)
    ranges = np.where(hit, r[first], laser.max_range)
    ranges = ranges + rng.normal(0, laser.noise_m, ranges.shape) * hit
    return ranges, hit


def build_submap(world: World, poses: NDArray[np.float64], sid: SubmapId,
                 laser: Laser | None = None, resolution: float = 0.1, seed: int = 0,
                 pose_noise: tuple[float, float] = (0.0, 0.0)) -> Submap:
    """A submap from scans at world ``poses (S, 3)``, in the frame of ``poses[0]``.

    ``pose_noise`` (metres, radians per scan) perturbs the poses the mapper believes, like a
    front-end's small local drift, so the submap is not a perfect copy of the world.
    """
    laser = laser or Laser()
    rng = np.random.default_rng(seed)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    ranges, hit = cast(world, poses, laser, rng)
    local = relative(poses[0], poses)
    if pose_noise[0] > 0 or pose_noise[1] > 0:
        steps = np.cumsum(rng.normal(0, 1, (len(poses), 3)) * [pose_noise[0], pose_noise[0],
                                                                pose_noise[1]], axis=0)
        steps[0] = 0
        local = local + steps
    half = np.radians(laser.fov_deg) / 2
    ang = np.linspace(-half, half, laser.beams)
    th = local[:, 2, None] + ang[None, :]
    ex = local[:, 0, None] + np.cos(th) * ranges
    ey = local[:, 1, None] + np.sin(th) * ranges
    hx, hy = ex[hit], ey[hit]
    # free samples along each beam up to just before its end
    fr = np.arange(0.0, laser.max_range, resolution * 0.7)
    frac = fr[None, None, :] < (ranges[..., None] - resolution)
    fx = (local[:, 0, None, None] + np.cos(th)[..., None] * fr)[frac]
    fy = (local[:, 1, None, None] + np.sin(th)[..., None] * fr)[frac]
    allx = np.concatenate([hx, fx, local[:, 0]])
    ally = np.concatenate([hy, fy, local[:, 1]])
    x0 = np.floor(allx.min() / resolution) * resolution - resolution
    y0 = np.floor(ally.min() / resolution) * resolution - resolution
    w = int(np.ceil((allx.max() - x0) / resolution)) + 2
    h = int(np.ceil((ally.max() - y0) / resolution)) + 2
    occ = np.full((h, w), UNKNOWN, dtype=np.uint8)
    fc = np.floor((fx - x0) / resolution).astype(np.int64)
    frow = np.floor((fy - y0) / resolution).astype(np.int64)
    occ[frow, fc] = FREE
    hc = np.floor((hx - x0) / resolution).astype(np.int64)
    hrow = np.floor((hy - y0) / resolution).astype(np.int64)
    occ[hrow, hc] = OCCUPIED
    return Submap(id=sid, resolution=resolution, origin=(float(x0), float(y0)), occupancy=occ,
                  vertical=np.zeros_like(occ), stamp=0.0, closed=True)


def straight_path(start: NDArray[np.float64], length_m: float = 4.0,
                  spacing_m: float = 0.25, turn_rad: float = 0.0) -> NDArray[np.float64]:
    """Poses along a gentle arc of ``length_m`` from ``start`` (world frame)."""
    n = int(length_m / spacing_m) + 1
    s = np.linspace(0, length_m, n)
    k = turn_rad / max(length_m, 1e-9)
    th = k * s
    if abs(k) < 1e-9:
        lx, ly = s, np.zeros_like(s)
    else:
        lx, ly = np.sin(th) / k, (1 - np.cos(th)) / k
    local = np.stack([lx, ly, th], axis=-1)
    return compose(np.asarray(start, dtype=np.float64), local)


def free_start(world: World, rng: np.random.Generator, clearance_m: float = 1.0,
               length_m: float = 4.0) -> NDArray[np.float64]:
    """A start pose whose straight path stays ``clearance_m`` away from obstacles."""
    wx, wy = world.size_m
    for _ in range(2000):
        p = np.array([rng.uniform(3, wx - 3), rng.uniform(3, wy - 3), rng.uniform(-np.pi, np.pi)])
        path = straight_path(p, length_m)
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        cx = path[:, 0, None] + clearance_m * np.cos(ang)
        cy = path[:, 1, None] + clearance_m * np.sin(ang)
        if not world.occupied(cx, cy).any() and not world.occupied(path[:, 0], path[:, 1]).any():
            return p
    raise RuntimeError("no free start pose found in the world")
