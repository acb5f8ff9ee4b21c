"""A stand-in robot: recorded readings published live as an rmw_zenoh robot would publish them
(CDR, attachment, liveliness tokens, ``/tf_static`` latched), for tests and benchmarks.

``play(node, readings, speed)`` re-stamps the readings onto the wall clock, as a robot's driver
stamps its sensors (``speed`` 2 plays a log twice as fast, a robot moving twice as fast), and
sends each when its time comes. Returns what it sent per topic and the wall time each scan left.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import replace

from agent.ros2 import messages as m
from agent.ros2.node import RosNode
from agent.ros2.types import IMU, LASER_SCAN, ODOMETRY, TF_MESSAGE
from agent.sensors import Imu, LaserScan, Odometry, SensorReading


def imu_msg(imu: Imu, frame: str = "base_link"):
    return m.default_msg(
        IMU, header=m.header(imu.stamp, frame),
        orientation=m.quaternion(0.0, imu.roll, imu.pitch),
        angular_velocity=m.default_msg("geometry_msgs/msg/Vector3", z=float(imu.yaw_rate)))


def play(node: RosNode, readings: Iterable[SensorReading], speed: float = 1.0,
         scan_topic: str = "scan", odom_topic: str = "odom", imu_topic: str = "imu",
         laser_frame: str = "laser") -> dict[str, int]:
    """Publish ``readings`` (stamp order) live; blocks until the last is sent."""
    scans = node.publisher(scan_topic, LASER_SCAN)
    odom = node.publisher(odom_topic, ODOMETRY)
    imu = node.publisher(imu_topic, IMU)
    tf = node.publisher("/tf_static", TF_MESSAGE, latched=True)
    sent = {"scan": 0, "odom": 0, "imu": 0, "tf_static": 0}
    mount = None
    t0 = first = None
    for r in readings:
        if first is None:
            first, t0 = r.stamp, time.time() + 0.2
        due = t0 + (r.stamp - first) / speed
        wait = due - time.time()
        if wait > 0:
            time.sleep(wait)
        live = replace(r, stamp=due)
        if isinstance(live, LaserScan):
            if live.sensor_pose != mount:
                mount = live.sensor_pose
                tf.put(m.tf_message([m.transform(due, "base_link", laser_frame, mount)]))
                sent["tf_static"] += 1
            scans.put(m.scan_msg(live, laser_frame))
            sent["scan"] += 1
        elif isinstance(live, Odometry):
            odom.put(m.odom_msg(live))
            sent["odom"] += 1
        elif isinstance(live, Imu):
            imu.put(imu_msg(live))
            sent["imu"] += 1
    return sent
