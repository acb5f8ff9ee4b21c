"""Unit checks of the front-end's stages: grid, registration, EKF, GPS filter, terrain cost."""

from __future__ import annotations

import numpy as np
import pytest
from test_slam_world import raycast, segments

from agent.geometry import compose, inverse, transform_points
from agent.sensors import Compass, GpsFix, Imu, LaserScan, Odometry, TerrainProfile
from agent.slam import LocalSlam, LocalSlamOptions
from agent.slam.ekf import MotionModel, PoseEkf
from agent.slam.gps_filter import GpsFilter, origin_prior
from agent.slam.grid import LogOddsGrid, vertical_cost
from agent.slam.options import EkfOptions, GpsOptions, GridOptions, RegistrationOptions
from agent.slam.registration import ReferenceCloud, ScanRegistration, scan_normals
from protocol.submap import FREE, OCCUPIED, UNKNOWN

ANGLES = np.deg2rad(np.arange(-135, 135.25, 0.5))


def _scan_points(pose, discs=None, noise=0.0, seed=0):
    r = raycast(pose[:2], pose[2] + ANGLES, segments(), 20.0, discs)
    r = r + np.random.default_rng(seed).normal(0, noise, r.shape)
    ok = np.isfinite(r)
    return np.stack([r[ok] * np.cos(ANGLES[ok]), r[ok] * np.sin(ANGLES[ok])], axis=-1)


# ------------------------------------------------------------------------------ grid
def test_grid_marks_the_wall_occupied_and_the_ray_free() -> None:
    g = LogOddsGrid(10.0, GridOptions())
    dirs = np.array([[1.0, 0.0]])
    for _ in range(3):  # along the middle of a row of cells
        g.insert_scan(np.array([0.0, 0.05]), dirs, np.array([4.85]), np.array([[5.02, 0.05]]))
    sm = g.render(submap_id=("r", 0), stamp=0.0, closed=False, revision=1)  # type: ignore[arg-type]
    occ = sm.occupied_points()
    assert len(occ) == 1 and np.allclose(occ[0], [5.05, 0.05])
    col = lambda x: int((x - sm.origin[0]) / 0.1)  # noqa: E731
    row = int((0.05 - sm.origin[1]) / 0.1)
    assert (sm.occupancy[row, col(0.5):col(4.5)] == FREE).all()
    assert set(np.unique(sm.occupancy)) <= {FREE, UNKNOWN, OCCUPIED}
    # cropped to what was observed, not the whole allocation
    assert sm.shape[1] <= 55 and sm.shape[0] <= 3


def test_grid_forgets_a_thing_that_is_seen_through_many_times() -> None:
    g = LogOddsGrid(10.0, GridOptions())
    dirs = np.array([[1.0, 0.0]])
    for _ in range(2):  # a person stands at 3 m
        g.insert_scan(np.zeros(2), dirs, np.array([2.85]), np.array([[3.0, 0.0]]))
    assert g.is_occupied_at(np.array([[3.0, 0.0]]))[0]
    for _ in range(8):  # ... and walks away: the wall at 6 m shows through
        g.insert_scan(np.zeros(2), dirs, np.array([5.85]), np.array([[6.0, 0.0]]))
    assert not g.is_occupied_at(np.array([[3.0, 0.0]]))[0]
    assert g.is_seen_through(np.array([[3.0, 0.0]]))[0]
    assert g.is_occupied_at(np.array([[6.0, 0.0]]))[0]


def test_vertical_cost_of_a_ramp_and_a_step() -> None:
    o = GridOptions()
    d = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
    flat = vertical_cost(d, np.zeros(5), o)[1]
    ramp = vertical_cost(d, d * np.tan(0.3), o)[1]  # 0.3 rad slope
    step = vertical_cost(np.array([0.5, 1.0, 1.1, 1.5]), np.array([0, 0, 0.3, 0.3]), o)[1]
    assert (flat == 0).all()
    assert np.all(np.abs(ramp.astype(int) - round(0.3 / o.slope_max * 255)) <= 1)
    assert list(step) == [0, 255, 0]
    with pytest.raises(ValueError, match="differ"):
        vertical_cost(d, np.zeros(4), o)


def test_terrain_profile_lands_in_the_b_channel() -> None:
    slam = LocalSlam("rv")
    slam.add(Odometry(stamp=0.0, pose=(0.0, 0.0, 0.0)))
    d = np.linspace(0.3, 3.0, 28).astype(np.float32)
    h = np.where(d > 2.0, 0.4, 0.0).astype(np.float32)
    slam.add(TerrainProfile(stamp=0.1, distances=d, heights=h))
    sm = slam.render()
    assert sm.vertical.max() == 255
    rows, cols = np.nonzero(sm.vertical == 255)
    x = sm.origin[0] + (cols + 0.5) * sm.resolution
    assert np.all(np.abs(x - 2.0) < 0.15)


# ------------------------------------------------------------------------------ registration
def _reference(pose):
    o = RegistrationOptions()
    pts = transform_points(pose, _scan_points(pose))
    ref = ReferenceCloud(o)
    n, line, ok = scan_normals(pts, pose[:2], o)
    ref.add(pts[ok], n[ok], line[ok])
    ref.rebuild()
    return ref


def test_registration_recovers_a_known_offset() -> None:
    ref = _reference(np.array([-6.0, -5.0, 0.3]))
    truth = np.array([-5.7, -4.9, 0.33])
    reg = ScanRegistration()
    pts = reg.prepare(_scan_points(truth, noise=0.01, seed=1))
    res = reg.register(pts, ref, truth + [0.15, -0.1, 0.04])
    assert res.ok and res.inlier_fraction > 0.8
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.01
    assert abs(res.pose[2] - truth[2]) < np.deg2rad(0.1)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_registration_ignores_people_in_the_scan() -> None:
    ref = _reference(np.array([-6.0, -5.0, 0.3]))
    truth = np.array([-5.8, -4.9, 0.31])
    crowd = np.array([[-4.5, -4.2, 0.25], [-4.0, -4.8, 0.25], [-3.8, -3.6, 0.3], [-5.0, -3.5, 0.2]])
    reg = ScanRegistration()
    pts = reg.prepare(_scan_points(truth, discs=crowd, noise=0.01, seed=2))
    res = reg.register(pts, ref, truth + [0.05, 0.05, -0.02])
    assert res.ok
    assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.015


def test_registration_falls_back_to_a_search_when_icp_is_lost() -> None:
    ref = _reference(np.array([-6.0, -5.0, 0.0]))
    truth = np.array([-6.0, -5.0, 0.0])
    reg = ScanRegistration()
    pts = reg.prepare(_scan_points(truth, noise=0.005))
    res = reg.register(pts, ref, truth + [0.35, -0.3, 0.12])
    assert res.ok and np.hypot(*(res.pose[:2] - truth[:2])) < 0.02


def test_a_voxel_no_line_reached_explains_a_point_but_does_not_pull() -> None:
    """Corners and clutter count a scan point as matched and pull on nothing (as
    point-to-point partners they broke the raw logs: docs/replay.md, "Corners and isolated
    returns as partners"); a wall pulls the same scan into place."""
    rng = np.random.default_rng(3)
    posts = rng.uniform(-8.0, 8.0, (120, 2))
    ref = ReferenceCloud()
    ref.add(posts, np.zeros_like(posts), np.zeros(len(posts), dtype=bool))
    ref.rebuild()
    assert not ref.is_line.any() and np.allclose(ref.normals, 0.0)
    truth = np.array([0.3, -0.2, 0.05])
    prior = truth + [0.05, -0.04, 0.01]
    res = ScanRegistration().register(transform_points(inverse(truth), posts), ref, prior)
    assert res.ok and res.inlier_fraction > 0.9
    assert np.allclose(res.pose, prior)
    # the same check with a wall, which does pull across itself
    wall = np.stack([np.linspace(-8, 8, 161), np.full(161, 2.0)], axis=-1)
    ref = ReferenceCloud()
    ref.add(wall, np.tile([0.0, -1.0], (len(wall), 1)), np.ones(len(wall), dtype=bool))
    ref.rebuild()
    res = ScanRegistration().register(transform_points(inverse(truth), wall), ref, prior)
    assert abs(res.pose[1] - truth[1]) < 0.005 < abs(prior[1] - truth[1])


def test_far_posts_pull_a_scan_registered_far_apart_and_near_ones_never() -> None:
    """Scan points beyond ``far_range`` pair point-to-point with voxels no line reached, but
    only in a registration of a scan far from the previous one (keyframe spacing): the far
    returns are the heading's long lever there (docs/replay.md, "Far returns as partners")."""
    rng = np.random.default_rng(4)
    truth = np.array([0.3, -0.2, 0.05])
    prior = truth + [0.06, -0.05, 0.012]
    reg = ScanRegistration()
    for lo, hi, pulls in ((6.0, 12.0, True), (1.0, 4.0, False)):
        ang, rad = rng.uniform(-np.pi, np.pi, 150), rng.uniform(lo, hi, 150)
        posts = truth[:2] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)
        ref = ReferenceCloud()
        ref.add(posts, np.zeros_like(posts), np.zeros(len(posts), dtype=bool))
        ref.rebuild()
        scan = transform_points(inverse(truth), posts)
        res = reg.register(scan, ref, prior, far_apart=True)
        assert res.ok
        if pulls:
            assert np.hypot(*(res.pose[:2] - truth[:2])) < 0.005
            assert abs(res.pose[2] - truth[2]) < np.deg2rad(0.05)
        else:
            assert np.allclose(res.pose, prior)
        # a scan a few centimetres from the last: no point-to-point rows at any range
        assert np.allclose(reg.register(scan, ref, prior).pose, prior)


def test_registration_without_reference_reports_failure() -> None:
    res = ScanRegistration().register(np.zeros((50, 2)), ReferenceCloud(), np.zeros(3))
    assert not res.ok


# ------------------------------------------------------------------------------ EKF
def test_ekf_prediction_composes_and_grows_uncertainty() -> None:
    ekf, model = PoseEkf(), MotionModel()
    for _ in range(10):
        ekf.predict(model.increment(np.array([0.1, 0.0, np.pi / 20]), None, 0.1, slip=False))
    expected = np.zeros(3)
    for _ in range(10):
        expected = compose(expected, [0.1, 0.0, np.pi / 20])
    assert np.allclose(ekf.x, expected)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)
    ekf.reset()
    assert np.all(ekf.x == 0) and np.all(ekf.P == 0)


def test_tilt_switches_to_the_model_that_trusts_registration() -> None:
    model = MotionModel(EkfOptions())
    flat = model.increment(np.array([0.1, 0.0, 0.0]), None, 0.1, slip=False)
    slip = model.increment(np.array([0.1, 0.0, 0.0]), None, 0.1, slip=True)
    assert slip.covariance[0, 0] > 50 * flat.covariance[0, 0]
    # in the front-end, a tilted IMU sets the slip model, and the EKF then follows the match
    slam = LocalSlam("rt")
    slam.add(Imu(stamp=0.0, yaw_rate=0.0, roll=0.2, pitch=0.0))
    assert slam._slip
    slam.add(Imu(stamp=0.05, yaw_rate=0.0, roll=0.01, pitch=0.0))
    assert not slam._slip


def test_gyro_is_fused_with_odometry_heading() -> None:
    model = MotionModel(EkfOptions())
    inc = model.increment(np.array([0.1, 0.0, 0.05]), 0.01, 0.1, slip=False)
    # the gyro is far less noisy than the wheels' heading, so the fused turn is near it
    assert abs(inc.delta[2] - 0.01) < 0.01
    assert inc.covariance[2, 2] < model.increment(np.array([0.1, 0.0, 0.05]), None, 0.1,
                                                  slip=False).covariance[2, 2]


def test_ekf_gate_rejects_a_jump_but_takes_small_corrections() -> None:
    ekf = PoseEkf()
    ekf.predict(MotionModel().increment(np.array([0.1, 0.0, 0.0]), None, 0.1, slip=False))
    r = np.diag([1e-6, 1e-6, 1e-7])
    assert not ekf.update_pose(np.array([0.9, 0.5, 0.3]), r)
    assert ekf.update_pose(np.array([0.11, 0.005, 0.001]), r)
    assert abs(ekf.x[0] - 0.11) < 0.005


# ------------------------------------------------------------------------------ GPS
DATUM = (281200.0, 6132400.0)


def _fix(t, x, y, hdop=0.9, sats=10, fix=True):
    return GpsFix(stamp=t, easting=DATUM[0] + x, northing=DATUM[1] + y, hdop=hdop,
                  satellites=sats, fix=fix)


def test_gps_quality_thresholds_and_compass_needed() -> None:
    f = GpsFilter(DATUM, GpsOptions())
    assert f.on_fix(_fix(0.0, 10, 20), np.zeros(3), 0.0).reason == "no_compass"
    f.on_compass(Compass(stamp=0.0, heading=0.5))
    assert f.on_fix(_fix(0.1, 10, 20, hdop=2.0), np.zeros(3), 0.0).reason == "quality"
    assert f.on_fix(_fix(0.1, 10, 20, sats=6), np.zeros(3), 0.0).reason == "quality"
    assert f.on_fix(_fix(0.1, np.nan, np.nan, fix=False), np.zeros(3), 0.0).reason == "no_fix"


def test_gps_filter_initialises_then_gates_multipath() -> None:
    f = GpsFilter(DATUM, GpsOptions())
    rng = np.random.default_rng(0)
    start = np.array([10.0, 20.0, 0.5])
    decisions = []
    for k in range(20):
        chain = np.array([0.5 * k, 0.0, 0.0])  # dead-reckoned: straight along chain x
        true = compose(start, chain)
        f.on_compass(Compass(stamp=float(k), heading=float(true[2] + rng.normal(0, 0.05))))
        x, y = true[:2] + rng.normal(0, 1.0, 2)
        if k == 12:
            x += 20.0  # multipath outlier with a good HDOP
        decisions.append(f.on_fix(_fix(float(k), x, y), chain, 0.5 * k))
    reasons = [d.reason for d in decisions]
    assert reasons[:2] == ["initialising", "initialising"] and decisions[2].accepted
    assert reasons[12] == "gated"
    assert sum(d.accepted for d in decisions) >= 17
    assert np.hypot(*(f.T[:2] - start[:2])) < 1.5
    # the measured pose is in the fleet frame: UTM minus the datum
    assert np.hypot(*(decisions[-1].pose[:2] - compose(start, [9.5, 0, 0])[:2])) < 4.0


def test_origin_prior_moves_the_fix_back_to_the_submap_origin() -> None:
    robot = np.array([10.0, 5.0, np.pi / 2])
    local = np.array([2.0, 0.0, 0.0])  # 2 m ahead of the origin
    z, info = origin_prior(robot, np.diag([1.0, 1.0, 0.01]), local)
    assert np.allclose(z, [10.0, 3.0, np.pi / 2])
    assert np.all(np.linalg.eigvalsh(info) > 0)


def test_front_end_emits_at_most_one_gps_prior_per_submap() -> None:
    slam = LocalSlam("rg", LocalSlamOptions(), datum=DATUM)
    events = []
    slam.add(Odometry(stamp=0.0, pose=(0.0, 0.0, 0.0)))
    for k in range(8):
        slam.add(Compass(stamp=k + 0.05, heading=0.0))
        events += slam.add(_fix(k + 0.1, 5.0, 7.0))
    priors = [e for e in events if type(e).__name__ == "GpsPrior"]
    assert len(priors) == 1
    assert priors[0].submap == slam.current_pose()[0]
    assert np.hypot(priors[0].z[0] - 5.0, priors[0].z[1] - 7.0) < 1e-6


def test_scan_with_sensor_offset_builds_the_map_in_the_robot_frame() -> None:
    """A scanner mounted 0.3 m ahead: the wall 5 m ahead of the robot is 4.7 m from it."""
    slam = LocalSlam("rs")
    slam.add(Odometry(stamp=0.0, pose=(0.0, 0.0, 0.0)))
    ang = np.deg2rad(np.arange(-20, 20.5, 0.5))
    r = (4.7 / np.cos(ang)).astype(np.float32)
    for k in range(3):
        slam.add(LaserScan(stamp=0.1 * (k + 1), ranges=r, angle_min=float(ang[0]),
                           angle_increment=float(np.deg2rad(0.5)), range_max=20.0,
                           sensor_pose=(0.3, 0.0, 0.0)))
    x = slam.render().occupied_points()[:, 0]
    assert np.all(np.abs(x - 5.0) < 0.1)


def test_prior_search_seeds_icp_within_a_step_of_a_far_prior() -> None:
    """A prior 0.3 m and 12 deg off with a covariance that says so: the lattice search over
    that uncertainty lands within one step of the truth; a tight covariance searches nothing."""
    ref = _reference(np.array([-6.0, -5.0, 0.3]))
    truth = np.array([-5.2, -4.6, 0.3 + np.deg2rad(15)])
    o = RegistrationOptions(prior_search=True)
    reg = ScanRegistration(o)
    pts = reg.prepare(_scan_points(truth, noise=0.01, seed=1))
    wide = np.diag([0.15**2, 0.15**2, np.deg2rad(6) ** 2])
    window = reg._search_window(wide)
    assert window is not None
    assert window[0] == pytest.approx(0.45) and np.degrees(window[1]) == pytest.approx(18.0)
    for off in ([0.3, -0.2, np.deg2rad(-12)], [-0.25, 0.3, np.deg2rad(14)]):
        seed = reg._prior_search(pts, ref, truth + off, *window)
        assert np.hypot(*(seed[:2] - truth[:2])) < 0.15  # one 10 cm lattice step
        assert abs(np.degrees(seed[2] - truth[2])) < 1.0
        res = reg.register(pts, ref, truth + off, wide)
        assert res.ok and np.hypot(*(res.pose[:2] - truth[:2])) < 0.01
    assert reg._search_window(np.diag([0.02**2, 0.02**2, np.deg2rad(0.3) ** 2])) is None
    assert ScanRegistration()._search_window(wide) is None  # off by default


@pytest.mark.parametrize("second_source", [False, True])
def test_a_scan_between_odometry_readings_is_predicted_with_the_measured_velocity(
        second_source: bool) -> None:
    """A scan 0.1 s after the last odometry reading is extrapolated at the robot's velocity
    (1 m/s here); a second odometry source 0.2 ms after the first and 2 cm off (the Intel log's
    ODOM beside its FLASER poses) must not read as 100 m/s."""
    slam = LocalSlam("r1")
    readings = [Odometry(stamp=0.1 * k, pose=(0.1 * k, 0.0, 0.0)) for k in range(11)]
    if second_source:
        readings.append(Odometry(stamp=1.0002, pose=(1.02, 0.0, 0.0)))
    for r in readings:
        slam.add(r)
    ranges = np.full(181, 5.0, dtype=np.float32)
    slam.add(LaserScan(stamp=1.1, ranges=ranges, angle_min=-np.pi / 2,
                       angle_increment=np.pi / 180, range_max=30.0))
    _, pose = slam.current_pose()
    assert pose[0] == pytest.approx(1.1, abs=0.05)
    assert abs(pose[1]) < 1e-9 and abs(pose[2]) < 1e-9


@pytest.mark.parametrize("step", [0.05, 0.5])
def test_the_reference_keeps_up_with_scans_far_apart(step: float) -> None:
    """Scans 5 cm apart join the matched reference every ``rebuild_every`` scans; scans 0.5 m
    apart (a keyframe log) each join it at once, so the next scan matches the newest one."""
    slam = LocalSlam("rk")
    start = np.array([-6.0, -5.0, 0.3])
    queued = []
    for k in range(6):
        pose = compose(start, np.array([step * k, 0.0, 0.0]))
        slam.add(Odometry(stamp=0.1 * k, pose=(step * k, 0.0, 0.0)))
        r = raycast(pose[:2], pose[2] + ANGLES, segments(), 20.0).astype(np.float32)
        slam.add(LaserScan(stamp=0.1 * k + 0.001, ranges=r, angle_min=float(ANGLES[0]),
                           angle_increment=float(np.deg2rad(0.5)), range_max=20.0))
        queued.append(slam.reference.queued)
    assert queued == ([0, 1, 2, 0, 1, 2] if step < 0.15 else [0] * 6)
    _, est = slam.current_pose()
    assert np.hypot(*(est[:2] - [5 * step, 0.0])) < 0.05
