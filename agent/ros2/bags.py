"""rosbag2 bags (sqlite3 and MCAP, through rosbags): a robot's readings written and read back.

Writing puts a robot's scans on ``/scan`` (frame ``laser``), its odometry on ``/odom``
(``odom -> base_link``) and the laser mount on ``/tf_static`` (``base_link -> laser``, again
whenever the mount changes), each message at its own stamp. Reading takes the same three
topics (names are options) and yields the readings in stamp order; a scan before any mount on
``/tf_static`` uses the identity mount and that is noted in the report. Anything the reader
cannot use (a bad message, a wrong type on a chosen topic) is listed in the report with the
topic and reason, and reading goes on.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from agent.ros2 import messages as m
from agent.ros2.types import LASER_SCAN, ODOMETRY, TF_MESSAGE, typestore
from agent.sensors import LaserScan, Odometry, SensorReading

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


@dataclass(frozen=True)
class BagTopics:
    """Topic and frame names of one robot in a bag."""

    scan: str = "/scan"
    odom: str = "/odom"
    tf_static: str = "/tf_static"
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    laser_frame: str = "laser"


@dataclass
class BagReport:
    """What reading a bag found: messages per topic, skipped topics and every bad message."""

    path: str = ""
    counts: dict[str, int] = field(default_factory=dict)
    skipped_topics: dict[str, str] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors

    def summary(self) -> str:
        msgs = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        return (f"{self.path}: {msgs}; {len(self.errors)} bad messages"
                + "".join(f"\n  {e}" for e in self.errors[:20])
                + "".join(f"\n  note: {n}" for n in self.notes))


def _latched() -> Qos:
    """The QoS tf_static is offered with: reliable, transient local, keep last 1."""
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


def write_bag(readings: Iterable[SensorReading], out: str | Path, storage: str = "mcap",
              topics: BagTopics | None = None) -> dict[str, int]:
    """Write scans, odometry and laser mounts of ``readings`` as a rosbag2 folder ``out``
    (which must not exist); returns the messages written per topic."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {storage!r}")
    t = topics or BagTopics()
    ts = typestore()
    counts = {t.scan: 0, t.odom: 0, t.tf_static: 0}
    with Writer(Path(out), version=9, storage_plugin=STORAGES[storage]) as w:
        scan_c = w.add_connection(t.scan, LASER_SCAN, typestore=ts)
        odom_c = w.add_connection(t.odom, ODOMETRY, typestore=ts)
        tf_c = w.add_connection(t.tf_static, TF_MESSAGE, typestore=ts,
                                offered_qos_profiles=[_latched()])
        mount = None
        for r in readings:
            if isinstance(r, LaserScan):
                if r.sensor_pose != mount:
                    mount = r.sensor_pose
                    tf = m.tf_message([m.transform(r.stamp, t.base_frame, t.laser_frame, mount)])
                    w.write(tf_c, m.to_ns(r.stamp), ts.serialize_cdr(tf, TF_MESSAGE))
                    counts[t.tf_static] += 1
                msg = m.scan_msg(r, t.laser_frame)
                w.write(scan_c, m.to_ns(r.stamp), ts.serialize_cdr(msg, LASER_SCAN))
                counts[t.scan] += 1
            elif isinstance(r, Odometry):
                msg = m.odom_msg(r, t.odom_frame, t.base_frame)
                w.write(odom_c, m.to_ns(r.stamp), ts.serialize_cdr(msg, ODOMETRY))
                counts[t.odom] += 1
    return counts


def read_bag(path: str | Path, topics: BagTopics | None = None,
             report: BagReport | None = None) -> Iterator[SensorReading]:
    """The robot's Odometry and LaserScan readings of the bag folder ``path``, in stamp order
    (odometry before a scan of the same stamp). Raises ValueError when ``path`` is no bag or
    has neither the scan nor the odometry topic."""
    t = topics or BagTopics()
    report = report if report is not None else BagReport()
    report.path = str(path)
    ts = typestore()
    want = {t.scan: LASER_SCAN, t.odom: ODOMETRY, t.tf_static: TF_MESSAGE}
    try:
        reader = Reader(Path(path))
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for every kind of bad folder
        raise ValueError(f"{path}: not a readable rosbag2 folder ({exc})") from None
    try:
        conns = []
        for c in reader.connections:
            if c.topic not in want:
                report.skipped_topics[c.topic] = "not chosen"
            elif c.msgtype != want[c.topic]:
                report.skipped_topics[c.topic] = f"type {c.msgtype}, expected {want[c.topic]}"
            else:
                conns.append(c)
        found = {c.topic for c in conns}
        if t.scan not in found or t.odom not in found:
            raise ValueError(f"{path}: needs {t.scan} ({LASER_SCAN}) and {t.odom} ({ODOMETRY}); "
                             f"has {sorted(c.topic + ' ' + c.msgtype for c in reader.connections)}")
        readings = _decode(reader.messages(connections=conns), t, ts, report)
    finally:
        reader.close()
    readings.sort(key=lambda k: k[0])
    yield from (r for _, r in readings)


def _decode(stream, t: BagTopics, ts, report: BagReport) -> list:
    mount = None
    out: list = []
    for k, (conn, _ns, raw) in enumerate(stream):
        report.counts[conn.topic] = report.counts.get(conn.topic, 0) + 1
        try:
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == t.tf_static:
                for tf in msg.transforms:
                    if tf.header.frame_id == t.base_frame and tf.child_frame_id == t.laser_frame:
                        mount = m.planar(tf)
            elif conn.topic == t.odom:
                r = m.odom_reading(msg)
                out.append(((r.stamp, 0, k), r))
            else:
                if mount is None:
                    mount = (0.0, 0.0, 0.0)
                    report.notes.append(f"no {t.base_frame} -> {t.laser_frame} on {t.tf_static} "
                                        "before the first scan: laser mounted at the base")
                r = m.scan_reading(msg, mount)
                out.append(((r.stamp, 1, k), r))
        except Exception as exc:  # a bad message is reported, never fatal
            report.errors.append(f"{conn.topic} message {report.counts[conn.topic]}: {exc}")
    return out
