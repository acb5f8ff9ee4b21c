"""End-to-end front-end checks on the synthetic hall (tests/slam/test_slam_world.py).

The robot drives a loop through a hall with a doorway while a person walks across unannounced
and another robot, announced in KnownMovers, drives ahead. The chain of submaps must close every
4 m with constraints that agree with ground truth, and the submaps overlaid at their true poses
must draw the walls as sharply as the ground-truth raster, without the movers.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_slam_world import raster, raycast, segments, simulate, wall_distance

from agent.geometry import inverse, relative, transform_points
from agent.sensors import GpsFix, KnownMovers, LaserScan, Odometry
from agent.slam import (
    LocalSlam,
    LocalSlamOptions,
    OdometryConstraint,
    SubmapClosed,
    SubmapUpdated,
)
from agent.slam.options import GridOptions
from protocol.submap import FREE_THRESHOLD, OCCUPIED_THRESHOLD, UNKNOWN


@pytest.fixture(scope="module")
def hall_run():
    """Run the front-end over 45 s of the hall once; tests inspect the outcome."""
    run = simulate(45.0, seed=3)
    slam = LocalSlam("r1")
    truth = {t: p for t, p in zip(run.scan_stamps, run.scan_truth, strict=True)}
    events, opened = [], {0: run.scan_stamps[0]}
    for reading in run.readings:
        for ev in slam.add(reading):
            events.append(ev)
            if isinstance(ev, OdometryConstraint):
                opened[ev.to.seq] = reading.stamp
    events += slam.finish()
    return run, slam, events, opened, truth


def test_submaps_close_every_four_metres(hall_run) -> None:
    run, slam, events, opened, truth = hall_run
    closed = [e for e in events if isinstance(e, SubmapClosed)]
    constraints = [e for e in events if isinstance(e, OdometryConstraint)]
    # 45 s at 1 m/s: 11 closes on distance, plus the final one from finish()
    assert len(constraints) == 11 and len(closed) == 12
    for c in constraints:
        assert c.to.seq == c.frm.seq + 1 and c.frm.robot == "r1"
        assert 3.4 <= np.hypot(c.z[0], c.z[1]) <= 4.3  # chord of a >= 4 m path
        assert c.information.shape == (3, 3)
        assert np.all(np.linalg.eigvalsh(c.information) > 0)
    assert all(e.submap.closed for e in closed)
    assert [e.submap.id.seq for e in closed] == list(range(12))


def test_constraints_match_ground_truth(hall_run) -> None:
    run, slam, events, opened, truth = hall_run
    errs = []
    for c in (e for e in events if isinstance(e, OdometryConstraint)):
        gt = relative(truth[opened[c.frm.seq]], truth[opened[c.to.seq]])
        errs.append((np.hypot(*(c.z[:2] - gt[:2])), abs(c.z[2] - gt[2])))
    errs = np.asarray(errs)
    assert np.median(errs[:, 0]) < 0.02, errs
    assert np.median(np.degrees(errs[:, 1])) < 0.2, errs


def test_overlay_at_true_poses_is_as_sharp_as_the_raster(hall_run) -> None:
    run, slam, events, opened, truth = hall_run
    gt, (x0, y0) = raster(segments())
    res = 0.1
    occupied = np.zeros_like(gt)
    observed = np.zeros_like(gt)
    for e in (e for e in events if isinstance(e, SubmapClosed)):
        sm = e.submap
        pose = truth[opened[sm.id.seq]]
        rows, cols = np.nonzero(sm.occupancy != UNKNOWN)
        local = np.stack([sm.origin[0] + (cols + 0.5) * res, sm.origin[1] + (rows + 0.5) * res], -1)
        for mask, out in ((sm.occupancy[rows, cols] > OCCUPIED_THRESHOLD, occupied),
                          (np.ones(len(rows), bool), observed)):
            g = transform_points(pose, local[mask])
            c = np.floor((g[:, 0] - x0) / res).astype(int)
            r = np.floor((g[:, 1] - y0) / res).astype(int)
            ok = (r >= 0) & (r < gt.shape[0]) & (c >= 0) & (c < gt.shape[1])
            out[r[ok], c[ok]] = True

    from scipy.ndimage import binary_dilation

    near_gt = binary_dilation(gt, iterations=1)
    near_pred = binary_dilation(occupied, iterations=1)
    precision = (occupied & near_gt).sum() / occupied.sum()
    visible = gt & binary_dilation(observed, iterations=1)
    recall = (visible & near_pred).sum() / visible.sum()
    assert precision > 0.97, precision
    assert recall > 0.9, recall


def test_each_submap_draws_walls_one_cell_thick(hall_run) -> None:
    """In its own frame, each submap has about as many wall cells as the ground-truth raster
    rendered on the same grid (a smeared wall would have two or three times as many)."""
    from scipy.ndimage import binary_dilation

    run, slam, events, opened, truth = hall_run
    for sm in (e.submap for e in events if isinstance(e, SubmapClosed)):
        inv = inverse(truth[opened[sm.id.seq]])
        segs = segments()
        local = np.concatenate([transform_points(inv, segs[:, :2]),
                                transform_points(inv, segs[:, 2:])], axis=1)
        gt, _ = raster(local, sm.resolution, (*sm.origin, 0, 0), shape=sm.shape)
        occ = sm.occupancy > OCCUPIED_THRESHOLD
        seen = binary_dilation(occ, iterations=1)
        matched = gt & seen
        assert occ.sum() <= 1.3 * matched.sum(), (sm.id, occ.sum(), matched.sum())
        assert (occ & binary_dilation(gt, iterations=1)).sum() >= 0.97 * occ.sum(), sm.id


def test_movers_leave_no_phantom_obstacles(hall_run) -> None:
    """Neither the unannounced person nor the announced robot ends up in a closed submap."""
    run, slam, events, opened, truth = hall_run
    closed = [e.submap for e in events if isinstance(e, SubmapClosed)]
    phantoms = total = 0
    for sm in closed[:-1]:  # the last one was cut off by finish(): nothing saw through it after
        pts = transform_points(truth[opened[sm.id.seq]], sm.occupied_points())
        phantoms += int((wall_distance(pts, segments()) > 0.25).sum())
        total += len(pts)
    # a handful of cells where the person stood while nothing later saw through them
    assert phantoms <= 0.005 * total, (phantoms, total)


@pytest.mark.parametrize("announced", [True, False])
def test_known_movers_never_become_obstacles(announced: bool) -> None:
    """A robot standing 3 m ahead: masked when announced, mapped (it is there) when not."""
    segs = np.array([[6.0, -3.0, 6.0, 3.0]])
    disc = np.array([[3.0, 0.5, 0.3]])
    angles = np.deg2rad(np.arange(-135, 135.25, 0.5))
    slam = LocalSlam("r6")
    for k in range(20):
        t = 0.1 * k
        slam.add(Odometry(stamp=t, pose=(0.0, 0.0, 0.0)))
        if announced:
            slam.add(KnownMovers(stamp=t, positions=disc[:, :2].copy(), radius=0.5))
        r = raycast(np.zeros(2), angles, segs, 20.0, disc)
        slam.add(LaserScan(stamp=t, ranges=r.astype(np.float32), angle_min=float(angles[0]),
                           angle_increment=float(np.deg2rad(0.5)), range_max=20.0))
    pts = slam.render().occupied_points()
    near_disc = np.hypot(pts[:, 0] - 3.0, pts[:, 1] - 0.5) < 0.5
    near_wall = np.abs(pts[:, 0] - 6.0) < 0.15
    assert near_wall.sum() > 40
    if announced:
        assert near_disc.sum() == 0
    else:
        assert near_disc.sum() >= 3


def test_updates_every_five_seconds_while_open() -> None:
    """A robot standing still never closes its submap but re-sends its grid every 5 s."""
    run = simulate(12.0, seed=1, speed=0.0)
    slam = LocalSlam("r2", LocalSlamOptions(update_period=5.0))
    updates = [e for r in run.readings for e in slam.add(r) if isinstance(e, SubmapUpdated)]
    assert len(updates) == 2
    assert [u.submap.revision for u in updates] == [1, 2]
    assert not any(u.submap.closed for u in updates)
    assert slam.current_pose()[0].seq == 0
    assert np.hypot(*slam.current_pose()[1][:2]) < 0.02


def test_bad_readings_raise_clear_errors_and_keep_state() -> None:
    slam = LocalSlam("r3")
    slam.add(Odometry(stamp=1.0, pose=(0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="bad pose"):
        slam.add(Odometry(stamp=1.1, pose=(np.nan, 0.0, 0.0)))
    with pytest.raises(ValueError, match="stamp order"):
        slam.add(Odometry(stamp=0.5, pose=(0.0, 0.0, 0.0)))
    with pytest.raises(TypeError, match="cannot use"):
        slam.add("not a reading")  # type: ignore[arg-type]
    slam.add(Odometry(stamp=1.2, pose=(0.1, 0.0, 0.0)))
    assert np.allclose(slam.current_pose()[1], [0.1, 0.0, 0.0])
    # a scan with nothing in range integrates free space only and does not crash
    empty = LaserScan(stamp=1.3, ranges=np.full(10, np.inf, np.float32), angle_min=-0.5,
                      angle_increment=0.1, range_max=20.0)
    assert slam.add(empty) == []


def test_no_gps_without_datum_and_gps_ignored_indoors() -> None:
    slam = LocalSlam("r4")
    assert slam.add(GpsFix(stamp=0.0, easting=1.0, northing=2.0, hdop=0.8, satellites=10)) == []
    with pytest.raises(ValueError, match="datum"):
        LocalSlam("r5", datum=(np.nan, 0.0))


@pytest.mark.parametrize("no_return", [np.inf, 20.0, 25.0])
def test_a_no_return_frees_at_most_the_missing_data_length_and_marks_nothing(no_return) -> None:
    """Beams that returned nothing (inf, or at/beyond range_max) are missing data: free space up
    to ``missing_data_ray_length`` along them, never an obstacle; returns still draw walls."""
    length = 4.0
    grid = GridOptions(missing_data_ray_length=length)
    slam = LocalSlam("r6", LocalSlamOptions(grid=grid))
    n = 181
    ranges = np.full(n, no_return, np.float32)
    ranges[:40] = 3.0  # a wall arc at 3 m on the right, nothing seen elsewhere
    for k in range(6):
        slam.add(Odometry(stamp=float(k), pose=(0.0, 0.0, 0.0)))
        slam.add(LaserScan(stamp=float(k), ranges=ranges, angle_min=-np.pi / 2,
                           angle_increment=np.pi / (n - 1), range_max=20.0))
    sub = slam.render()
    rows, cols = np.indices(sub.occupancy.shape)
    x = sub.origin[0] + (cols + 0.5) * sub.resolution
    y = sub.origin[1] + (rows + 0.5) * sub.resolution
    dist, bearing = np.hypot(x, y), np.arctan2(y, x)
    sector = bearing > np.deg2rad(-90 + 40 + 3)  # the no-return beams, away from the wall arc
    occupied = sub.occupancy > OCCUPIED_THRESHOLD
    free = sub.occupancy < FREE_THRESHOLD
    assert not (occupied & sector).any()
    assert (free & sector & (dist > length - 0.5)).any()  # free up to the set length ...
    assert not (free & sector & (dist > length + sub.resolution * 1.5)).any()  # ... no further
    wall = occupied & (np.abs(dist - 3.0) < 0.2) & (bearing < np.deg2rad(-55))
    assert wall.sum() >= 10
