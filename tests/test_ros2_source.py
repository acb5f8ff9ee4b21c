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
