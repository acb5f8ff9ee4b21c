"""CARMEN log reader: every message type, malformed lines, ordering, and the shared real logs."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from agent.eval.relations import match_stamps, read_relations, relations_error
from agent.io.carmen import CarmenReport, read_carmen, read_carmen_arrays
from agent.sensors import LaserScan, Odometry

RANGES = " ".join(["1.5"] * 180)
FLASER = f"FLASER 180 {RANGES} 1.2 2.0 0.5 1.0 2.0 0.5 {{t}} nohost 0.1"


def _write(tmp_path, lines, name="log.clf", gz=False):
    path = tmp_path / name
    text = "\n".join(lines) + "\n"
    if gz:
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    return path


def test_flaser_gives_odometry_and_scan_with_laser_offset(tmp_path):
    path = _write(tmp_path, ["# comment", "PARAM robot_front_laser_max 40.0 nohost 0",
                             FLASER.format(t="10.5")])
    rep = CarmenReport()
    out = list(read_carmen(path, rep))
    assert rep.ok and rep.params["robot_front_laser_max"] == "40.0"
    odo, scan = out
    assert isinstance(odo, Odometry) and isinstance(scan, LaserScan)
    assert odo.stamp == scan.stamp == 10.5
    assert odo.pose == (1.0, 2.0, 0.5)
    # Laser 0.2 m ahead of the robot along its heading 0.5 rad -> offset in the robot frame.
    np.testing.assert_allclose(scan.sensor_pose, (0.2 * np.cos(0.5), -0.2 * np.sin(0.5), 0.0),
                               atol=1e-12)
    assert len(scan.ranges) == 180 and scan.range_max == 40.0
    assert scan.angle_min == pytest.approx(-np.pi / 2)
    assert scan.angle_increment == pytest.approx(np.pi / 180)


def test_odom_robotlaser_rawlaser_and_ignored_types(tmp_path):
    lines = [
        "ODOM 1.0 2.0 0.3 0.5 0.1 0.0 5.0 nohost 0.0",
        "ROBOTLASER1 0 -1.5708 3.1416 0.0175 30.0 0.01 0 3 1.0 2.0 3.0 0 "
        "0.1 0.0 0.0 0.0 0.0 0.0 0.5 0.1 0.3 0.2 0.0 6.0 nohost 0.1",
        "RAWLASER1 0 -1.5708 3.1416 0.0175 30.0 0.01 0 2 4.0 5.0 2 9 9 7.0 nohost 0.2",
        "TRUEPOS 1 2 3 4 5 6 8.0 nohost 0.3",
    ]
    rep = CarmenReport()
    out = list(read_carmen(_write(tmp_path, lines), rep))
    assert rep.ok, rep.summary()
    kinds = [type(r).__name__ for r in out]
    assert kinds == ["Odometry", "Odometry", "LaserScan", "LaserScan"]
    assert out[0].pose == (1.0, 2.0, 0.3) and out[0].stamp == 5.0
    robot = out[2]
    assert robot.stamp == 6.0 and robot.range_max == 30.0
    np.testing.assert_allclose(robot.ranges, [1, 2, 3])
    np.testing.assert_allclose(robot.sensor_pose, (0.1, 0.0, 0.0), atol=1e-12)
    assert out[3].stamp == 7.0 and len(out[3].ranges) == 2
    assert rep.ignored == {"TRUEPOS": 1}


def test_malformed_lines_are_reported_with_number_and_reason_and_reading_goes_on(tmp_path):
    lines = [
        FLASER.format(t="1.0"),
        "FLASER 180 1.0 2.0 nohost 0",                               # 2: too short
        "ODOM 1.0 abc 0.3 0.5 0.1 0.0 2.0 nohost 0.0",                # 3: not a number
        "ODOM 1.0 2.0 0.3 0.5 0.1 3.0 nohost 0.0",                    # 4: a field missing
        "BOGUS 1 2 3",                                                # 5: unknown type
        "ODOM 1.0 2.0 nan 0.5 0.1 0.0 4.0 nohost 0.0",                # 6: non-finite
        FLASER.format(t="5.0"),
    ]
    rep = CarmenReport()
    out = list(read_carmen(_write(tmp_path, lines, gz=True, name="x.clf.gz"), rep))
    assert [e.line for e in rep.errors] == [2, 3, 4, 5, 6]
    reasons = [e.reason for e in rep.errors]
    assert "expected" in reasons[0]
    assert "field 2 ('abc') is not a number" in reasons[1]
    assert "expected 6 numeric fields" in reasons[2]
    assert "unknown message type 'BOGUS'" in reasons[3]
    assert "non-finite" in reasons[4]
    assert [r.stamp for r in out] == [1.0, 1.0, 5.0, 5.0]
    assert "line 3" in rep.summary()


def test_out_of_order_stamps_are_reordered_within_the_window(tmp_path):
    lines = [
        "ODOM 0 0 0 0 0 0 10.0 nohost 0",
        "ODOM 0 0 0 0 0 0 9.2 nohost 0",       # 0.8 s late: reordered
        "ODOM 0 0 0 0 0 0 30.0 nohost 0",
        "ODOM 0 0 0 0 0 0 9.5 nohost 0",       # older than what was already emitted: reported
    ]
    rep = CarmenReport()
    out = list(read_carmen(_write(tmp_path, lines), rep))
    assert [r.stamp for r in out] == [9.2, 10.0, 30.0]
    assert [e.line for e in rep.errors] == [4] and "older" in rep.errors[0].reason


@pytest.fixture(scope="module", params=["intel", "aces"])
def real_log(request, datasets):
    path = datasets / "carmen" / f"{request.param}.clf.gz"
    if not path.exists():
        pytest.fail(f"dataset file missing: {path}", pytrace=False)
    rep = CarmenReport()
    arrays = read_carmen_arrays(path, rep)
    return request.param, rep, arrays


@pytest.mark.slow
def test_shared_logs_parse_with_zero_errors(real_log):
    name, rep, arrays = real_log
    assert rep.errors == [], rep.summary()
    expected = {"intel": (13631, 26915), "aces": (7374, 7375)}[name]
    assert (rep.counts["FLASER"], rep.counts["ODOM"]) == expected
    assert len(arrays["scan_stamps"]) == expected[0]
    assert np.all(np.diff(arrays["scan_stamps"]) >= 0)
    assert np.isfinite(arrays["scan_odometry"]).all()


@pytest.mark.slow
def test_relation_stamps_match_scans_within_1ms_and_odometry_scores(real_log, datasets):
    name, _, arrays = real_log
    rel = read_relations(datasets / "relations" / f"{name}.relations")
    st = arrays["scan_stamps"]
    assert (match_stamps(st, rel.t1, 1e-3) >= 0).all()
    assert (match_stamps(st, rel.t2, 1e-3) >= 0).all()
    # Raw odometry as the "SLAM result": every relation scored, error far above the published
    # SLAM figures (a few cm) but finite: the metric separates good from bad.
    res = relations_error(st, arrays["scan_odometry"], rel)
    assert res.n == len(rel) and res.unmatched == 0
    assert 0.05 < res.trans_mean < 20.0
    assert np.isfinite(res.rot_mean)


def test_a_localised_laser_pose_is_not_taken_for_a_mount(tmp_path):
    # Laser pose 30 m from the odometry pose (a corrected pose): the mount falls back to the
    # PARAM offset and the report says so once.
    far = f"FLASER 180 {RANGES} 31.0 2.0 0.5 1.0 2.0 0.5 {{t}} nohost 0.1"
    lines = ["PARAM robot_frontlaser_offset 0.12 nohost 0", far.format(t="1.0"),
             far.format(t="2.0")]
    rep = CarmenReport()
    scans = [r for r in read_carmen(_write(tmp_path, lines), rep) if isinstance(r, LaserScan)]
    assert [s.sensor_pose for s in scans] == [(0.12, 0.0, 0.0)] * 2
    assert len(rep.notes) == 1 and "robot_frontlaser_offset" in rep.notes[0]


@pytest.mark.parametrize(("n", "step_deg"), [(180, 1.0), (181, 1.0), (360, 0.5), (361, 0.5),
                                             (91, 2.0)])
def test_flaser_beam_geometry_follows_the_beam_count(tmp_path, n, step_deg):
    # The odd counts span exactly 180 deg, the even ones stop one step short of +90 deg (CARMEN's
    # guess for a SICK); a 361-beam scan is 0.5 deg steps, never 180/361.
    ranges = " ".join(["2.0"] * n)
    line = f"FLASER {n} {ranges} 0 0 0 0 0 0 1.0 nohost 0.1"
    scan = [r for r in read_carmen(_write(tmp_path, [line])) if isinstance(r, LaserScan)][0]
    half = 90.0
    assert np.degrees(scan.angle_min) == pytest.approx(-half)
    assert np.degrees(scan.angle_increment) == pytest.approx(step_deg)
    last = np.degrees(scan.angles[-1])
    assert last == pytest.approx(half if n % 2 else half - step_deg)


def test_no_return_readings_become_inf_and_zero_stays_zero(tmp_path):
    # 50 m (the default maximum), beyond it, the SICK cm- and mm-mode error codes are no
    # returns; 8.185 m (a real distance in cm mode) and 0 (too close) are not.
    values = [1.0, 50.0, 51.15, 81.91, 81.83, 32.767, 8.185, 0.0] + [2.0] * 172
    line = f"FLASER 180 {' '.join(map(str, values))} 0 0 0 0 0 0 1.0 nohost 0.1"
    scan = [r for r in read_carmen(_write(tmp_path, [line])) if isinstance(r, LaserScan)][0]
    assert np.isinf(scan.ranges[1:6]).all()
    assert scan.ranges[0] == 1.0 and scan.ranges[6] == pytest.approx(8.185)
    assert scan.ranges[7] == 0.0
    assert scan.valid_mask()[[0, 6]].all() and not scan.valid_mask()[1:6].any()
    assert not scan.valid_mask()[7]


def test_robotlaser_uses_its_own_geometry_and_max_range(tmp_path):
    # 0.5 deg steps from -45 deg, maximum 8 m: 8.0 and 9.0 are no returns.
    line = ("ROBOTLASER1 0 -0.785398 1.570796 0.0087266 8.0 0.01 0 4 1.0 7.9 8.0 9.0 0 "
            "0.0 0.0 0.0 0.0 0.0 0.0 0.5 0.1 0.3 0.2 0.0 6.0 nohost 0.1")
    rep = CarmenReport()
    scan = [r for r in read_carmen(_write(tmp_path, [line]), rep) if isinstance(r, LaserScan)][0]
    assert rep.ok, rep.summary()
    assert scan.angle_min == pytest.approx(-np.pi / 4)
    assert np.degrees(scan.angle_increment) == pytest.approx(0.5, rel=1e-4)
    assert list(np.isinf(scan.ranges)) == [False, False, True, True]


def test_neff_lines_of_the_corrected_logs_are_ignored(tmp_path):
    rep = CarmenReport()
    out = list(read_carmen(_write(tmp_path, ["NEFF 13.75 nohost 0", FLASER.format(t="1.0")]),
                           rep))
    assert rep.ok and rep.ignored == {"NEFF": 1} and len(out) == 2
