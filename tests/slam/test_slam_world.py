"""A small synthetic world for the front-end tests, and tests of the world itself.

Walls are line segments; moving things are discs. Ray casting is vectorised over beams x
segments. A robot drives a smooth loop with noisy wheel odometry, a noisy gyro and a 270 deg,
0.5 deg, 20 m scanner with range noise, so the front-end can be checked against exact ground
truth before (and besides) the fleet simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.geometry import relative, wrap_angle
from agent.sensors import Imu, KnownMovers, LaserScan, Odometry

ROOM = [
    # outer walls of a 24 m x 16 m hall
    (-12, -8, 12, -8), (12, -8, 12, 8), (12, 8, -12, 8), (-12, 8, -12, -8),
    # interior: a wall with a doorway, boxes, a slanted barrier
    (-4, -8, -4, -2.2), (-4, -1.0, -4, 3),
    (3, 2, 6, 2), (6, 2, 6, 4), (6, 4, 3, 4), (3, 4, 3, 2),
    (6.5, -1.5, 8.5, 1.0),
    (-9, 4, -7, 4), (-7, 4, -7, 6),
    (8, 6, 10, 6),
]


def segments(walls=ROOM) -> NDArray[np.float64]:
    return np.asarray(walls, dtype=np.float64)


def raycast(origin: NDArray[np.float64], angles: NDArray[np.float64], segs: NDArray[np.float64],
            max_range: float, discs: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Range along each beam to the nearest segment or disc ``(x, y, r)``; inf for none."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (B, 2)
    p, q = segs[:, :2], segs[:, 2:]
    e = q - p  # (S, 2)
    w = p - origin  # (S, 2)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    best = np.where(ok, t, np.inf).min(axis=1)
    if discs is not None and len(discs):
        c = discs[:, :2] - origin
        proj = d @ c.T  # (B, M)
        perp2 = (c**2).sum(axis=1)[None, :] - proj**2
        inside = discs[None, :, 2] ** 2 - perp2
        with np.errstate(invalid="ignore"):
            tt = proj - np.sqrt(inside)
        hit = (inside >= 0) & (tt > 0)
        best = np.minimum(best, np.where(hit, tt, np.inf).min(axis=1))
    return np.where(best <= max_range, best, np.inf)


def raster(segs: NDArray[np.float64], res: float = 0.1, extent=(-12.55, -8.55, 12.55, 8.55),
           shape: tuple[int, int] | None = None):
    """Ground-truth occupied cells of the walls, as a bool grid with rows growing with y.

    The default extent puts the walls (at whole metres) through cell centres, so a wall is one
    cell thick in the raster as it is in a well-registered map."""
    x0, y0, x1, y1 = extent
    h, w = shape or (int(round((y1 - y0) / res)), int(round((x1 - x0) / res)))
    grid = np.zeros((h, w), dtype=bool)
    for sx, sy, ex, ey in segs:
        n = int(np.hypot(ex - sx, ey - sy) / (res * 0.25)) + 2
        t = np.linspace(0, 1, n)
        cols = np.floor((sx + t * (ex - sx) - x0) / res).astype(int)
        rows = np.floor((sy + t * (ey - sy) - y0) / res).astype(int)
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        grid[rows[ok], cols[ok]] = True
    return grid, (x0, y0)


def loop_path(t: NDArray[np.float64], speed: float = 1.0) -> NDArray[np.float64]:
    """True poses on a rounded loop through the hall and the doorway, at ``speed`` m/s."""
    # way-points of a closed route (metres), then arc-length parametrised by dense sampling
    way = np.array([[-8, -5], [-6, -1.8], [-4, -1.6], [-2, -1.8], [1, -4], [9, -6.5], [10, 0],
                    [8, 5], [1, 6], [-2, 5.5], [-5, 5], [-6, 1.5], [-9.5, 0.5], [-10, -5],
                    [-8, -5]], dtype=float)
    # Catmull-Rom spline through the way-points
    pts = []
    n = len(way) - 1
    for i in range(n):
        p0, p1, p2, p3 = way[i - 1 if i else n - 1], way[i], way[i + 1], way[(i + 2) % n]
        s = np.linspace(0, 1, 200, endpoint=False)[:, None]
        pts.append(0.5 * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3))
    pts = np.concatenate(pts)
    seg = np.hypot(*np.diff(pts, axis=0, append=pts[:1]).T)
    arc = np.concatenate([[0], np.cumsum(seg)])
    total = arc[-1]
    closed = np.concatenate([pts, pts[:1]])
    s = np.mod(t * speed, total)
    x = np.interp(s, arc, closed[:, 0])
    y = np.interp(s, arc, closed[:, 1])
    ds = 0.05
    xa, ya = np.interp(np.mod(s + ds, total), arc, closed[:, 0]), np.interp(
        np.mod(s + ds, total), arc, closed[:, 1])
    return np.stack([x, y, np.arctan2(ya - y, xa - x)], axis=-1)


@dataclass
class SyntheticRun:
    """Readings in stamp order plus the true pose at every scan stamp."""

    readings: list = field(default_factory=list)
    scan_stamps: list = field(default_factory=list)
    scan_truth: list = field(default_factory=list)


def simulate(duration: float = 30.0, seed: int = 0, range_noise: float = 0.01,
             odom_noise: float = 0.03, person: bool = True, known_robot: bool = True,
             speed: float = 1.0) -> SyntheticRun:
    """Drive the loop for ``duration`` s: odometry and IMU at 50 Hz, scans at 10 Hz.

    A person (disc, r = 0.25 m) walks across the hall unannounced; another robot (disc,
    r = 0.3 m) follows the route 3 m ahead and is announced in KnownMovers.
    """
    rng = np.random.default_rng(seed)
    segs = segments()
    run = SyntheticRun()
    dt = 0.02
    times = np.arange(0.0, duration, dt)
    truth = loop_path(times, speed)
    ahead = loop_path(times + 3.0 / max(speed, 1e-3), speed)
    odo = np.zeros(3)
    bias = 1.0 + rng.normal(0, odom_noise)
    angles = np.deg2rad(np.arange(-135, 135.25, 0.5))
    for k, t in enumerate(times):
        if k:
            d = relative(truth[k - 1], truth[k])
            dist = np.hypot(d[0], d[1])
            noisy = d * [bias, bias, 1.0] + rng.normal(0, 1, 3) * [
                odom_noise * dist, odom_noise * dist * 0.5, odom_noise * dist * 0.5 + 1e-4]
            c, s = np.cos(odo[2]), np.sin(odo[2])
            odo = np.array([odo[0] + c * noisy[0] - s * noisy[1],
                            odo[1] + s * noisy[0] + c * noisy[1], wrap_angle(odo[2] + noisy[2])])
            rate = wrap_angle(truth[k, 2] - truth[k - 1, 2]) / dt + rng.normal(0, 0.01)
        else:
            rate = 0.0
        run.readings.append(Imu(stamp=t, yaw_rate=float(rate), roll=0.0, pitch=0.0))
        run.readings.append(Odometry(stamp=t, pose=(float(odo[0]), float(odo[1]), float(odo[2]))))
        if k % 5 == 0:
            discs = []
            if person:
                px = -11 + (t * 0.7) % 22
                discs.append((px, 0.5 + 2 * np.sin(0.3 * t), 0.25))
            if known_robot:
                discs.append((ahead[k, 0], ahead[k, 1], 0.3))
                rel = relative(truth[k], np.array([ahead[k, 0], ahead[k, 1], 0.0]))
                run.readings.append(KnownMovers(stamp=t, positions=rel[None, :2], radius=0.5))
            rr = raycast(truth[k, :2], truth[k, 2] + angles, segs, 20.0,
                         np.asarray(discs) if discs else None)
            rr = rr + rng.normal(0, range_noise, rr.shape)
            run.readings.append(LaserScan(stamp=t, ranges=rr.astype(np.float32),
                                          angle_min=float(angles[0]), angle_increment=float(
                                              np.deg2rad(0.5)), range_max=20.0))
            run.scan_stamps.append(t)
            run.scan_truth.append(truth[k])
    run.scan_truth = np.asarray(run.scan_truth)
    return run


def test_raycast_hits_the_nearest_wall() -> None:
    segs = np.array([[2.0, -5, 2.0, 5], [4.0, -5, 4.0, 5]])
    r = raycast(np.zeros(2), np.array([0.0, np.pi / 4, np.pi]), segs, 20.0)
    assert np.allclose(r[:2], [2.0, 2.0 * np.sqrt(2)])
    assert np.isinf(r[2])


def test_raycast_sees_discs_in_front_of_walls() -> None:
    segs = np.array([[5.0, -5, 5.0, 5]])
    r = raycast(np.zeros(2), np.array([0.0]), segs, 20.0, np.array([[2.0, 0.0, 0.5]]))
    assert np.isclose(r[0], 1.5)


def wall_distance(points: NDArray[np.float64], segs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance from each point ``(N, 2)`` to the nearest segment."""
    a, b = segs[:, :2], segs[:, 2:]
    ab = b - a
    t = np.clip(((points[:, None, :] - a) * ab).sum(-1) / (ab**2).sum(-1), 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.min(np.linalg.norm(points[:, None, :] - q, axis=-1), axis=1)


def test_route_keeps_clear_of_walls() -> None:
    p = loop_path(np.arange(0.0, 80.0, 0.1))
    d = wall_distance(p[:, :2], segments())
    assert d.min() > 0.3, d.min()


def test_loop_path_moves_at_the_requested_speed() -> None:
    p = loop_path(np.array([0.0, 1.0]), speed=1.0)
    assert abs(np.hypot(*(p[1, :2] - p[0, :2])) - 1.0) < 0.02
