"""rosbag2 bags: CARMEN logs written as bags (MCAP and sqlite3) and replayed like the log."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import main
from agent.io.carmen import read_carmen
from agent.replay.carmen_replay import score
from agent.replay.pipeline import ReplayPipeline, RobotStream
from agent.replay.profile import load_profile
from agent.ros2.bags import BagReport, BagTopics, read_bag, write_bag
from agent.ros2.messages import euler, exact_yaw, quaternion
from agent.ros2.replay import replay_bag
from agent.ros2.types import typestore
from agent.sensors import LaserScan, Odometry


def _readings(n: int = 20) -> list:
    out = []
    for k in range(n):
        t = 1_000_000_000.0 + 0.1 * k
        out.append(Odometry(t, (0.05 * k, 0.01 * k, 0.02 * k)))
        mount = (0.1, 0.0, 0.0) if k < n // 2 else (0.2, 0.0, np.pi)
        out.append(LaserScan(t, np.linspace(1.0, 5.0, 90, dtype=np.float32), -np.pi / 2,
                             np.pi / 90, 30.0, sensor_pose=mount))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_round_trip_keeps_every_reading(tmp_path, storage) -> None:
    src = _readings()
    counts = write_bag(src, tmp_path / "bag", storage=storage)
    assert counts == {"/scan": 20, "/odom": 20, "/tf_static": 2}  # the mount changed once
    report = BagReport()
    back = list(read_bag(tmp_path / "bag", report=report))
    assert report.ok and report.counts == counts
    assert [type(r) for r in back] == [type(r) for r in src]
    for a, b in zip(src, back, strict=True):
        assert abs(a.stamp - b.stamp) < 1e-6
        if isinstance(a, LaserScan):
            assert np.array_equal(a.ranges, b.ranges)
            assert np.allclose(a.sensor_pose, b.sensor_pose, atol=1e-12)
            assert b.range_max == a.range_max
        else:
            assert np.allclose(a.pose, b.pose, atol=1e-12)


def test_bag_topic_options_and_clear_errors(tmp_path) -> None:
    t = BagTopics(scan="/r1/scan", odom="/r1/odom")
    write_bag(_readings(4), tmp_path / "bag", topics=t)
    with pytest.raises(ValueError, match="needs /scan"):
        list(read_bag(tmp_path / "bag"))
    assert len(list(read_bag(tmp_path / "bag", t))) == 8
    with pytest.raises(ValueError, match="not a readable rosbag2 folder"):
        list(read_bag(tmp_path))


def test_bad_message_is_reported_and_reading_goes_on(tmp_path) -> None:
    """A corrupt scan is listed with its topic and number; the other readings still come."""
    from rosbags.rosbag2 import Writer

    ts = typestore()
    good = write_bag(_readings(3), tmp_path / "ok")
    assert good["/scan"] == 3
    with Writer(tmp_path / "bad", version=9) as w:
        c = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        o = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        from agent.ros2 import messages as m

        w.write(o, 1, ts.serialize_cdr(m.odom_msg(Odometry(1.0, (0, 0, 0))),
                                       "nav_msgs/msg/Odometry"))
        w.write(c, 2, b"\x00\x01\x00\x00\xff\xff")  # truncated CDR
    report = BagReport()
    back = list(read_bag(tmp_path / "bad", report=report))
    assert len(back) == 1 and isinstance(back[0], Odometry)
    assert not report.ok and "/scan message 1" in report.errors[0]
    assert main(["replay", str(tmp_path / "bad")]) == 2


@pytest.mark.slow
def test_intel_slice_bag_matches_carmen_path(datasets, tmp_path, capsys) -> None:
    """Intel's first 120 s through ``convert`` to MCAP, replayed: the log's readings (the scan
    angles, float32 in sensor_msgs/LaserScan, restored to the log's float64 geometry by
    ``agent.io.beams.exact_angle``; the odometry yaw, a quaternion in nav_msgs/Odometry,
    restored to the log's decimal by ``exact_yaw``; the stamps, integer nanoseconds, back to the
    same floats) and so exactly the CARMEN path's relations error (the issue asks within 2 %)."""
    log = datasets / "carmen" / "intel.clf.gz"
    rel = datasets / "relations" / "intel.relations"
    bag = tmp_path / "intel"
    assert main(["convert", str(log), "--to-rosbag2", str(bag), "--duration", "120"]) == 0
    assert "wrote" in capsys.readouterr().out
    first = None
    direct = []
    for r in read_carmen(log):
        first = r.stamp if first is None else first
        if r.stamp >= first + 120:
            break
        direct.append(r)
    from_bag = list(read_bag(bag))
    assert len(from_bag) == len(direct)
    for a, b in zip(direct, from_bag, strict=True):
        assert type(a) is type(b) and a.stamp == b.stamp  # ns in the bag: Unix stamps exact
        if isinstance(a, LaserScan):
            assert np.array_equal(a.ranges, b.ranges) and a.sensor_pose == b.sensor_pose
            assert b.angle_min == a.angle_min and b.angle_increment == a.angle_increment
        else:
            assert a.pose == b.pose  # yaw through a quaternion, restored by exact_yaw
    via_log = score(_Replayed(ReplayPipeline(load_profile("carmen")).run(
        [RobotStream("r1", direct)])), rel)
    rep = replay_bag(bag)
    via_bag = score(rep, rel)
    assert rep.report.ok and via_bag.n == via_log.n >= 30
    # the same readings, the same replay
    assert via_bag.trans_mean == pytest.approx(via_log.trans_mean, rel=1e-9)
    assert via_bag.rot_mean_deg == pytest.approx(via_log.rot_mean_deg, rel=1e-9)
    assert via_bag.trans_mean < 0.025  # the CARMEN slice's bound (replay/test_replay_carmen.py)
    assert main(["replay", str(bag), "--relations", str(rel), "--json", "--no-progress"]) == 0
    fig = json.loads(capsys.readouterr().out)
    assert fig["scans"] == rep.log_scans
    assert fig["trans_err_mean"] == pytest.approx(via_bag.trans_mean)


class _Replayed:
    def __init__(self, result) -> None:
        self.result = result


def test_exact_yaw_restores_log_decimals_and_leaves_other_yaws() -> None:
    """A yaw printed with 6 (or up to 9) decimals comes back from its quaternion as the float
    the text parses to; a yaw that is no short decimal is never moved beyond 8 ulp, and one
    that is not near a short decimal is kept as it is."""
    rng = np.random.default_rng(3)
    texts = [f"{v:.6f}" for v in rng.uniform(-np.pi, np.pi, 2000)] + ["0.000000", "-0.002458",
                                                                       "3.141592", "1e-09"]
    tripped = [(float(t), euler(quaternion(float(t)))[2]) for t in texts]
    assert any(back != logged for logged, back in tripped)  # the trip does move some
    assert all(exact_yaw(back) == logged for logged, back in tripped)
    for v in rng.uniform(-np.pi, np.pi, 2000):
        assert exact_yaw(float(v)) == float(v)
        back = euler(quaternion(float(v)))[2]
        assert abs(exact_yaw(back) - back) <= 8 * np.spacing(max(abs(back), 1.0))
    assert np.isnan(exact_yaw(float("nan")))
