"""The live source's reorder buffer: stamp order, late readings, scans without odometry."""

from __future__ import annotations

import numpy as np

from agent.ros2.source import ReorderBuffer
from agent.sensors import Imu, LaserScan, Odometry


def scan(t: float) -> LaserScan:
    return LaserScan(t, np.ones(10, np.float32), -1.0, 0.2, 30.0)


def odom(t: float) -> Odometry:
    return Odometry(t, (t, 0.0, 0.0))


def stamps(out) -> list[float]:
    return [r.stamp for r, _ in out]


def test_out_of_order_readings_come_out_in_order() -> None:
    b = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.2, max_queue=100)
    for t in (0.0, 0.02, 0.01, 0.04, 0.03):
        b.push("odom", odom(t), 0.0)
    b.push("scan", scan(0.025), 0.0)
    # the scan waits until odometry has passed it; odometry waits for the scan stream
    assert stamps(b.pop()) == [0.0, 0.01, 0.02, 0.025]
    b.push("scan", scan(0.05), 0.0)
    b.push("odom", odom(0.06), 0.0)
    assert stamps(b.pop()) == [0.03, 0.04, 0.05]
    assert b.stats.dropped == {}


def test_late_reading_is_counted_not_reordered() -> None:
    b = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.2, max_queue=100)
    for t in (0.0, 0.1, 0.2):
        b.push("odom", odom(t), 0.0)
    b.push("scan", scan(0.15), 0.0)
    assert stamps(b.pop()) == [0.0, 0.1, 0.15]
    b.push("odom", odom(0.12), 0.0)  # older than what was released
    assert b.stats.dropped["late"] == 1


def test_scan_without_odometry_near_it_is_skipped_and_reported() -> None:
    b = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.1, max_queue=100)
    b.push("odom", odom(0.0), 0.0)
    b.push("scan", scan(0.5), 0.0)      # odometry resumes only at 1.0: a 1 s hole
    b.push("odom", odom(1.0), 0.0)
    b.push("scan", scan(1.05), 0.0)
    b.push("odom", odom(1.1), 0.0)
    out = b.pop()
    assert [type(r).__name__ for r, _ in out] == ["Odometry", "Odometry", "LaserScan"]
    assert stamps(out) == [0.0, 1.0, 1.05]
    assert b.stats.dropped["no_odometry"] == 1


def test_a_silent_stream_stops_holding_the_others_back_and_the_queue_is_bounded() -> None:
    b = ReorderBuffer(reorder_s=0.3, odom_gap_s=0.2, max_queue=5)
    b.push("imu", Imu(0.0, 0.0, 0.0, 0.0), 0.0)   # the IMU then goes quiet
    for k in range(1, 8):
        b.push("odom", odom(k * 0.5), 0.0)
    assert b.stats.dropped["overflow"] == 3
    # the oldest went (the IMU reading among them); odometry alone is active, so all is due
    assert stamps(b.pop()) == [1.5, 2.0, 2.5, 3.0, 3.5]


def test_the_first_scan_may_arrive_after_later_odometry() -> None:
    """At start a subscription's first sample can trail another's: odometry is not released
    before scans have been heard (or ``reorder_s`` of stamps have passed)."""
    b = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.2, max_queue=100)
    for t in (0.0, 0.05, 0.1):
        b.push("odom", odom(t), 0.0)
    assert b.pop() == []
    b.push("scan", scan(0.03), 0.0)
    assert stamps(b.pop()) == [0.0, 0.03]
    assert b.stats.dropped == {}
    lone = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.2, max_queue=100)
    for k in range(12):                           # a robot whose scans never come
        lone.push("odom", odom(k * 0.05), 0.0)
    assert stamps(lone.pop()) == [k * 0.05 for k in range(12)]


def test_a_stream_trailing_within_the_reorder_window_is_waited_for_not_dropped() -> None:
    """Scans decoded late (a starved thread) trail odometry by 2 s, inside a 3 s window: the
    buffer holds odometry back for them instead of passing them and dropping them as late."""
    b = ReorderBuffer(reorder_s=3.0, odom_gap_s=0.2, max_queue=1000)
    for k in range(0, 41):
        b.push("odom", odom(k * 0.05), 0.0)      # odometry up to 2.0 s
    b.push("scan", scan(0.025), 0.0)             # the scan stream is 1.975 s behind
    out = b.pop()
    assert stamps(out)[-1] == 0.025
    for t in (0.075, 0.125):
        b.push("scan", scan(t), 0.0)
    assert stamps(b.pop()) == [0.05, 0.075, 0.1, 0.125]
    assert b.stats.dropped == {}


def test_navsatfix_becomes_a_utm_fix_for_the_gps_filter() -> None:
    from agent.ros2 import messages as m
    from agent.ros2.types import NAV_SAT_FIX
    from agent.ros2.utm import to_utm

    # WGS84 meridian arc to 45 deg is 4,984,944.38 m; on the central meridian of zone 31
    # northing = 0.9996 x that, easting = 500 km
    e, n, z = to_utm(45.0, 3.0)
    assert z == 31 and abs(e - 500000.0) < 1e-6 and abs(n - 4982950.40) < 0.01
    cov = np.zeros(9)
    cov[0] = cov[4] = 1.0  # 1 m sigma east and north
    fix = m.default_msg(NAV_SAT_FIX, header=m.header(10.0, "gps"), latitude=45.0,
                        longitude=3.0, position_covariance=cov, position_covariance_type=2)
    g = m.gps_reading(fix, sigma_per_hdop=2.0, min_satellites=8)
    assert g.fix and g.hdop == 0.5 and g.satellites == 8 and abs(g.northing - n) < 1e-6
    unknown = m.default_msg(NAV_SAT_FIX, header=m.header(10.0, "gps"), latitude=45.0,
                            longitude=3.0)
    assert m.gps_reading(unknown, 2.0, 8).hdop == float("inf")  # rejected on quality
    fix.status.status = -1
    assert not m.gps_reading(fix, 2.0, 8).fix


def test_a_slow_gps_stream_does_not_hold_scans_back() -> None:
    from agent.sensors import GpsFix

    b = ReorderBuffer(reorder_s=0.5, odom_gap_s=0.2, max_queue=100)
    b.push("gps", GpsFix(0.0, 1.0, 2.0, 0.5, 8), 0.0)
    for t in (0.0, 0.01, 0.02):
        b.push("odom", odom(t), 0.0)
    b.push("scan", scan(0.015), 0.0)
    assert stamps(b.pop()) == [0.0, 0.0, 0.01, 0.015]
    b.push("gps", GpsFix(0.005, 1.0, 2.0, 0.5, 8), 0.0)
    assert b.stats.dropped["late:gps"] == 1


def test_garbage_samples_are_counted_never_fatal() -> None:
    """Random and truncated CDR on every live topic: each counted as a decode drop."""
    from agent.config import Ros2Config
    from agent.ros2 import messages as m
    from agent.ros2.source import RosSensorSource
    from agent.ros2.types import LASER_SCAN, ODOMETRY, typestore

    src = RosSensorSource(Ros2Config())
    rng = np.random.default_rng(0)
    good = bytes(typestore().serialize_cdr(m.odom_msg(odom(1.0)), ODOMETRY))
    scan_cdr = bytes(typestore().serialize_cdr(m.scan_msg(scan(1.0)), LASER_SCAN))
    samples = [rng.bytes(int(n)) for n in rng.integers(0, 300, 40)]
    samples += [good[:k] for k in range(0, len(good), 7)] + [scan_cdr[:-3]]
    for stream, msgtype in (("odom", ODOMETRY), ("scan", LASER_SCAN), ("imu",
                                                                        "sensor_msgs/msg/Imu")):
        on = src._sample(stream, msgtype)
        for data in samples:
            on(data, None, "k")
    assert sum(src.stats.dropped.values()) >= 3 * len(samples) - 3
    assert set(src.stats.dropped) <= {"decode:odom", "decode:scan", "decode:imu"}


def test_scans_before_their_mount_hold_odometry_back_and_are_not_dropped_as_late() -> None:
    """/tf_static (latched) can reach a loaded robot after its first scans: odometry must wait
    for them, not be released past them so that they turn late when the mount comes."""
    from agent.config import Ros2Config
    from agent.ros2 import messages as m
    from agent.ros2.source import RosSensorSource
    from agent.ros2.types import LASER_SCAN, ODOMETRY, TF_MESSAGE, typestore

    ts = typestore()
    src = RosSensorSource(Ros2Config(reorder_s=0.5))
    on_odom, on_scan = src._sample("odom", ODOMETRY), src._sample("scan", LASER_SCAN)
    for t in (0.0, 0.05, 0.1):
        on_odom(bytes(ts.serialize_cdr(m.odom_msg(odom(t)), ODOMETRY)), None, "k")
    on_scan(bytes(ts.serialize_cdr(m.scan_msg(scan(0.07), "laser"), LASER_SCAN)), None, "k")
    for t in (0.15, 0.2):
        on_odom(bytes(ts.serialize_cdr(m.odom_msg(odom(t)), ODOMETRY)), None, "k")
    assert stamps(src.buffer.pop()) == [0.0, 0.05]   # held at the waiting scan
    mount = m.tf_message([m.transform(0.0, "base_link", "laser", (0.1, 0.0, 0.0))])
    src._on_tf(bytes(ts.serialize_cdr(mount, TF_MESSAGE)), None, "k")
    on_scan(bytes(ts.serialize_cdr(m.scan_msg(scan(0.17), "laser"), LASER_SCAN)), None, "k")
    assert stamps(src.buffer.pop()) == [0.07, 0.1, 0.15, 0.17]
    assert src.stats.dropped == {}


def test_compass_only_from_an_absolute_known_imu_orientation() -> None:
    from agent.ros2 import messages as m
    from agent.ros2.types import IMU

    cov = np.zeros(9)
    imu = m.default_msg(IMU, header=m.header(3.0, "imu"), orientation=m.quaternion(0.7),
                        orientation_covariance=cov)
    c = m.compass_reading(imu)
    assert c is not None and abs(c.heading - 0.7) < 1e-12 and c.stamp == 3.0
    cov[0] = -1.0  # sensor_msgs/Imu: orientation unknown
    assert m.compass_reading(m.default_msg(IMU, header=m.header(3.0, "imu"),
                                           orientation_covariance=cov)) is None
