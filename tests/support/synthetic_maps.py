"""Synthetic submaps for tests and benchmarks: ray-cast crops of a synthetic world raster.

A world of walls and building blocks (occupied cells) with patches of rough ground (vertical
cost) is scanned by a virtual 270-degree, 20 m laser from two stops 4 m apart per submap (the
front-end closes a submap after 4 m); each submap is cropped to the cells it saw, like the
front-end's grids, with the front-end's trinary values (0 free, 255 occupied, 128 unseen). Their
true poses render a consistent map, so tests can compare the global
map with the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.submap import FREE, OCCUPIED, Submap, SubmapId

RES = 0.1


@dataclass(slots=True)
class World:
    """Occupancy (bool) and vertical cost (uint8) rasters; cell [row, col] at (col, row) * RES
    from ``origin``."""

    occupied: NDArray[np.bool_]
    vertical: NDArray[np.uint8]
    origin: tuple[float, float] = (0.0, 0.0)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.occupied.shape[1] * RES, self.occupied.shape[0] * RES


def make_world(width_m: float, height_m: float, seed: int = 0, blocks_per_100m2: float = 0.12
               ) -> World:
    """Random rectangular buildings (outlines, with door gaps) and free-standing walls."""
    rng = np.random.default_rng(seed)
    h, w = int(height_m / RES), int(width_m / RES)
    occ = np.zeros((h, w), dtype=bool)
    vert = np.zeros((h, w), dtype=np.uint8)
    n = int(width_m * height_m / 100 * blocks_per_100m2)
    for _ in range(n):
        bw, bh = rng.integers(20, 120, size=2)
        x0, y0 = rng.integers(0, w - bw), rng.integers(0, h - bh)
        if rng.random() < 0.6:  # building outline with a door
            occ[y0:y0 + bh, x0:x0 + 2] = occ[y0:y0 + bh, x0 + bw - 2:x0 + bw] = True
            occ[y0:y0 + 2, x0:x0 + bw] = occ[y0 + bh - 2:y0 + bh, x0:x0 + bw] = True
            d = rng.integers(2, bw - 12)
            occ[y0:y0 + 2, x0 + d:x0 + d + 10] = False
        elif rng.random() < 0.5:  # wall
            occ[y0:y0 + 2, x0:x0 + bw] = True
        else:  # rough ground
            vert[y0:y0 + bh, x0:x0 + bw] = rng.integers(40, 200)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    return World(occupied=occ, vertical=vert)


def scan_submap(world: World, pose: NDArray[np.float64], sid: SubmapId, stamp: float,
                step_m: float = 4.0, max_range: float = 20.0, beams: int = 271,
                fov: float = 1.5 * np.pi) -> Submap:
    """A submap opened at ``pose`` (world frame) from scans at the pose and ``step_m`` ahead,
    with a forward-looking laser of ``fov`` (270 degrees, like the MAGIC robots' LIDAR)."""
    x, y, th = (float(v) for v in pose)
    stops = np.array([[0.0, 0.0], [step_m, 0.0]])  # local frame: straight ahead
    ang = np.linspace(-fov / 2, fov / 2, beams)
    t = np.arange(0.0, max_range, RES * 0.7)
    # sample points of every beam of every stop, local frame
    px = stops[:, 0, None, None] + np.cos(ang)[None, :, None] * t[None, None, :]
    py = stops[:, 1, None, None] + np.sin(ang)[None, :, None] * t[None, None, :]
    c, s = np.cos(th), np.sin(th)
    wx, wy = x + c * px - s * py, y + s * px + c * py
    col = np.floor((wx - world.origin[0]) / RES).astype(np.int64)
    row = np.floor((wy - world.origin[1]) / RES).astype(np.int64)
    hgt, wid = world.occupied.shape
    valid = (col >= 0) & (col < wid) & (row >= 0) & (row < hgt)
    hit = np.zeros(col.shape, dtype=bool)
    hit[valid] = world.occupied[row[valid], col[valid]]
    hit |= ~valid
    any_hit = hit.any(axis=-1)
    first = np.where(any_hit, hit.argmax(axis=-1), t.size)
    seen = np.arange(t.size)[None, None, :] < first[..., None]
    # local grid covering everything seen
    fx, fy = px[seen], py[seen]
    hx = px[np.arange(2)[:, None], np.arange(beams)[None, :], np.minimum(first, t.size - 1)]
    hy = py[np.arange(2)[:, None], np.arange(beams)[None, :], np.minimum(first, t.size - 1)]
    real = any_hit & valid[np.arange(2)[:, None], np.arange(beams)[None, :],
                           np.minimum(first, t.size - 1)]
    hx, hy = hx[real], hy[real]
    allx, ally = np.concatenate([fx, hx, [0.0]]), np.concatenate([fy, hy, [0.0]])
    ox = np.floor(allx.min() / RES) * RES - RES
    oy = np.floor(ally.min() / RES) * RES - RES
    gw = int(np.ceil((allx.max() - ox) / RES)) + 2
    gh = int(np.ceil((ally.max() - oy) / RES)) + 2
    occ = np.full((gh, gw), 128, dtype=np.uint8)
    vert = np.zeros((gh, gw), dtype=np.uint8)
    fc = np.floor((fx - ox) / RES).astype(np.int64)
    fr = np.floor((fy - oy) / RES).astype(np.int64)
    occ[fr, fc] = FREE
    wsel = seen & valid
    vert[np.floor((py[wsel] - oy) / RES).astype(np.int64),
         np.floor((px[wsel] - ox) / RES).astype(np.int64)] = world.vertical[row[wsel], col[wsel]]
    hc = np.floor((hx - ox) / RES).astype(np.int64)
    hr = np.floor((hy - oy) / RES).astype(np.int64)
    occ[hr, hc] = OCCUPIED
    return Submap(id=sid, resolution=RES, origin=(float(ox), float(oy)), occupancy=occ,
                  vertical=vert, stamp=stamp, closed=True)


def random_walk_poses(world: World, n: int, robots: int, seed: int = 0, step_m: float = 4.0
                      ) -> list[tuple[SubmapId, NDArray[np.float64]]]:
    """Submap poses of ``robots`` robots driving 4 m per submap and avoiding walls."""
    rng = np.random.default_rng(seed)
    wm, hm = world.size_m
    out: list[tuple[SubmapId, NDArray[np.float64]]] = []
    per = [n // robots + (1 if r < n % robots else 0) for r in range(robots)]
    occ = world.occupied
    for r, count in enumerate(per):
        p = np.array([rng.uniform(5, wm - 5), rng.uniform(5, hm - 5), rng.uniform(-np.pi, np.pi)])
        for seq in range(count):
            out.append((SubmapId(f"r{r}", seq), p.copy()))
            for _ in range(20):  # turn until 4 m ahead is inside and clear
                th = p[2] + rng.normal(0, 0.4)
                ts = np.linspace(0, step_m, 20)
                xs, ys = p[0] + np.cos(th) * ts, p[1] + np.sin(th) * ts
                inside = (xs > 2) & (xs < wm - 2) & (ys > 2) & (ys < hm - 2)
                if inside.all():
                    c = (xs / RES).astype(int)
                    rr = (ys / RES).astype(int)
                    if not occ[rr, c].any():
                        break
                p[2] = rng.uniform(-np.pi, np.pi)
            p = np.array([p[0] + np.cos(th) * step_m, p[1] + np.sin(th) * step_m, th])
            p[0] = np.clip(p[0], 3, wm - 3)
            p[1] = np.clip(p[1], 3, hm - 3)
    return out


def make_submaps(world: World, n: int, robots: int = 7, seed: int = 0
                 ) -> tuple[dict[SubmapId, Submap], dict[SubmapId, NDArray[np.float64]]]:
    """``n`` submaps of ``robots`` robots on ``world`` and their true poses."""
    submaps: dict[SubmapId, Submap] = {}
    poses: dict[SubmapId, NDArray[np.float64]] = {}
    for i, (sid, pose) in enumerate(random_walk_poses(world, n, robots, seed)):
        submaps[sid] = scan_submap(world, pose, sid, stamp=1000.0 + 2.0 * sid.seq + 0.01 * i)
        poses[sid] = pose
    return submaps, poses
