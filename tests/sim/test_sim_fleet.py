"""The fleet simulator on the small scenario: determinism, order, rates and sensor models."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from agent.geometry import compose, relative, wrap_angle
from agent.sensors import (
    Compass,
    GpsFix,
    Imu,
    KnownMovers,
    LaserScan,
    Odometry,
    TerrainProfile,
)
from agent.sim import FleetSimulator, SensorOptions, load_scenario
from agent.sim.raycast import cast_naive


@pytest.fixture(scope="module")
def small():
    return load_scenario("small", seed=0)


@pytest.fixture(scope="module")
def full_run(small):
    """One complete run of the small scenario, shared by the sensor-model tests."""
    sim = FleetSimulator(small, seed=0)
    by_robot = {name: [] for name in small.robot_names}
    for name, reading in sim.run():
        by_robot[name].append(reading)
    return sim, by_robot


def _by_kind(readings, kind):
    return [r for r in readings if isinstance(r, kind)]


def test_same_seed_same_readings_and_other_seed_differs(small):
    a = list(FleetSimulator(small, seed=1).run(3.0))
    b = list(FleetSimulator(small, seed=1).run(3.0))
    c = list(FleetSimulator(small, seed=2).run(3.0))
    assert len(a) == len(b) == len(c)
    scans_a = [r for _, r in a if isinstance(r, LaserScan)]
    scans_b = [r for _, r in b if isinstance(r, LaserScan)]
    scans_c = [r for _, r in c if isinstance(r, LaserScan)]
    assert all(np.array_equal(x.ranges, y.ranges) for x, y in zip(scans_a, scans_b, strict=True))
    assert not all(np.array_equal(x.ranges, y.ranges)
                   for x, y in zip(scans_a, scans_c, strict=True))


def test_run_is_in_stamp_order_and_per_robot_stream_matches(small):
    sim = FleetSimulator(small, seed=0)
    fleet = list(sim.run(6.0))
    stamps = [r.stamp for _, r in fleet]
    assert stamps == sorted(stamps)
    assert {name for name, _ in fleet} == {"r1", "r2", "r3"}
    alone = list(sim.readings("r2", 6.0))
    share = [r for name, r in fleet if name == "r2"]
    assert len(alone) == len(share)
    for x, y in zip(alone, share, strict=True):
        assert type(x) is type(y) and x.stamp == y.stamp
        if isinstance(x, LaserScan):
            np.testing.assert_array_equal(x.ranges, y.ranges)
        if isinstance(x, Odometry):
            assert x.pose == y.pose


def test_sensor_rates_follow_the_options(small):
    opts = SensorOptions()
    readings = list(FleetSimulator(small, seed=0).readings("r1", 10.0))
    expected = {LaserScan: opts.laser.rate, Odometry: opts.odometry.rate, Imu: opts.imu.rate,
                GpsFix: opts.gps.rate, Compass: opts.compass.rate,
                TerrainProfile: opts.profiler.rate, KnownMovers: opts.known_movers.rate}
    for kind, rate in expected.items():
        assert len(_by_kind(readings, kind)) == pytest.approx(10.0 * rate, abs=1)
    scan = _by_kind(readings, LaserScan)[0]
    assert len(scan.ranges) == 541 and scan.range_max == 20.0
    assert np.degrees(scan.angle_increment * 540) == pytest.approx(270.0)


def test_noiseless_scans_match_the_world_and_show_other_robots(small):
    sim = FleetSimulator(small, seed=0, sensors=SensorOptions.noiseless())
    gt = sim.ground_truth
    scans = [(n, r) for n, r in sim.run(2.0) if isinstance(r, LaserScan)]
    saw_robot = False
    for name, scan in scans[::20]:
        sensor = compose(gt.pose(name, scan.stamp), np.array(scan.sensor_pose))
        walls = np.minimum(cast_naive(sensor, sim.pattern, small.world.segments), 20.0)
        # Never longer than the walls; shorter only where another robot or a mover stands.
        assert np.all(scan.ranges <= walls + 1e-4)
        closer = scan.ranges < walls - 1e-3
        if closer.any():
            saw_robot = True
            pts = scan.points()[closer[scan.valid_mask()]] if scan.valid_mask().any() else None
            world_pts = compose(gt.pose(name, scan.stamp),
                                np.c_[pts, np.zeros(len(pts))])[:, :2]
            others = [gt.pose(o, scan.stamp)[:2] for o in ("r1", "r2", "r3") if o != name]
            movers = list(m[0] for m in gt.mover_positions(scan.stamp).values())
            d = np.min([np.hypot(*(world_pts - c).T) for c in others + movers], axis=0)
            # A beam through a wall's very end may hit it in one caster and miss in the other.
            ends = small.world.segments.reshape(-1, 2)
            at_end = np.min(np.hypot(*(world_pts[:, None, :] - ends[None]).transpose(2, 0, 1)),
                            axis=1) < 0.05
            assert d[~at_end].max() < 0.6
    assert saw_robot, "robots start side by side; some scan must see another robot"


def test_noiseless_odometry_tracks_the_true_motion(small):
    sim = FleetSimulator(small, seed=0, sensors=SensorOptions.noiseless())
    odo = _by_kind(sim.readings("r1", 20.0), Odometry)
    true = sim.ground_truth.pose("r1", np.array([o.stamp for o in odo]))
    expected = relative(sim.ground_truth.odometry_origin("r1"), true)
    got = np.array([o.pose for o in odo])
    np.testing.assert_allclose(got[:, :2], expected[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(got[:, 2] - expected[:, 2]), 0, atol=1e-6)


def test_odometry_slip_grows_on_rough_ground(small, full_run):
    """Per-step odometry error per metre driven is larger where the vertical cost is high."""
    sim, by_robot = full_run
    gt = sim.ground_truth
    ratios = {"flat": [], "rough": []}
    for name, readings in by_robot.items():
        odo = _by_kind(readings, Odometry)
        st = np.array([r.stamp for r in odo])
        got = relative(np.array([r.pose for r in odo[:-1]]), np.array([r.pose for r in odo[1:]]))
        true_poses = gt.pose(name, st)
        want = relative(true_poses[:-1], true_poses[1:])
        dist = np.hypot(want[:, 0], want[:, 1])
        moving = dist > 0.02
        err = np.hypot(*(got[:, :2] - want[:, :2]).T)[moving] / dist[moving]
        cost = small.world.vertical_at(true_poses[1:, :2])[moving]
        ratios["flat"] += list(err[cost == 0])
        ratios["rough"] += list(err[cost > 0.2])
    assert len(ratios["rough"]) > 20, "some route must cross the rough patch or the ramp"
    assert np.mean(ratios["rough"]) > 1.5 * np.mean(ratios["flat"])


def test_gps_has_no_fix_indoors_and_about_five_metres_error_outside(small, full_run):
    sim, by_robot = full_run
    gt = sim.ground_truth
    fixes = [(name, g) for name, rs in by_robot.items() for g in _by_kind(rs, GpsFix)]
    indoor = [(n, g) for n, g in fixes if small.world.is_indoor(gt.pose(n, g.stamp)[None, :2])[0]]
    outdoor = [(n, g) for n, g in fixes if (n, g) not in indoor]
    assert indoor and outdoor
    assert all(not g.fix and np.isnan(g.easting) for _, g in indoor)
    assert all(g.fix for _, g in outdoor)
    err = np.array([[g.easting - small.datum[0] - gt.pose(n, g.stamp)[0],
                     g.northing - small.datum[1] - gt.pose(n, g.stamp)[1]] for n, g in outdoor])
    d = np.hypot(err[:, 0], err[:, 1])
    assert 0.5 < np.median(d) < 6.0
    assert all(0.5 < g.hdop < 5 and 4 <= g.satellites <= 14 for _, g in outdoor)


def test_compass_error_is_larger_in_the_interference_zone(small, full_run):
    sim, by_robot = full_run
    gt = sim.ground_truth
    zone = small.world.interference[0]
    inside, outside = [], []
    for name, readings in by_robot.items():
        for c in _by_kind(readings, Compass):
            p = gt.pose(name, c.stamp)
            e = abs(float(wrap_angle(c.heading - p[2])))
            (inside if np.hypot(p[0] - zone.x, p[1] - zone.y) < zone.radius * 0.5
             else outside).append(e)
    assert inside, "a route must pass the transformer"
    assert np.median(inside) > np.median(outside)
    assert np.degrees(np.median(outside)) < 10.0


def test_imu_sees_the_ramp_and_profiler_sees_it_ahead(small):
    sim = FleetSimulator(small, seed=0, sensors=SensorOptions.noiseless())
    readings = list(sim.readings("r2"))
    imu, prof = _by_kind(readings, Imu), _by_kind(readings, TerrainProfile)
    assert max(abs(i.pitch) for i in imu) > np.arctan(0.4 / 4.0) * 0.8
    assert max(float(np.abs(p.heights).max()) for p in prof) > 0.2
    # Yaw rate integrates to the true heading change.
    st = np.array([i.stamp for i in imu])
    yaw = np.sum([i.yaw_rate for i in imu]) / SensorOptions().imu.rate
    p = sim.ground_truth.pose("r2", st)
    turned = np.sum(wrap_angle(np.diff(p[:, 2])))
    assert yaw == pytest.approx(turned, abs=0.2)


def test_known_movers_are_the_other_robots_in_the_base_frame(small):
    sim = FleetSimulator(small, seed=0, sensors=SensorOptions.noiseless())
    km = _by_kind(sim.readings("r1", 2.0), KnownMovers)[0]
    gt = sim.ground_truth
    others = np.array([relative(gt.pose("r1", km.stamp), gt.pose(o, km.stamp))[:2]
                       for o in ("r2", "r3")])
    np.testing.assert_allclose(np.sort(km.positions, axis=0), np.sort(others, axis=0),
                               atol=1e-9)


def test_ground_truth_seen_cells_are_walls(small, full_run):
    seen = full_run[0].ground_truth.seen
    assert seen.sum() > 0.5 * (small.world.occupancy > 0).sum()
    # Every seen cell is a wall cell or touches one (hits land inside the wall's cell).
    near_wall = ndimage.binary_dilation(small.world.occupancy > 0, iterations=1)
    assert near_wall[seen].mean() > 0.99


def test_unknown_robot_and_bad_duration_raise(small):
    with pytest.raises(ValueError, match="no robots"):
        FleetSimulator(small, robots=["r9"])
    with pytest.raises(ValueError, match="no robot"):
        next(FleetSimulator(small).readings("zz"))
    with pytest.raises(ValueError, match=">= 0"):
        next(FleetSimulator(small).run(-1.0))


def test_observe_fills_the_same_seen_raster_as_a_run(small):
    a, b = FleetSimulator(small, seed=0), FleetSimulator(small, seed=5)
    for _ in a.run(8.0):
        pass
    seen = b.observe(8.0)      # noise-free: the seed does not matter for what is seen
    np.testing.assert_array_equal(seen, a.ground_truth.seen)
