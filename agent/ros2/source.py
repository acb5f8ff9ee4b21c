"""A robot's live ROS 2 sensor topics on Zenoh as the agent's reading source
(``[sensors] source = "ros2"``).

Subscribes (rmw_zenoh or zenoh-bridge-ros2dds keys) to the robot's sensor_msgs/LaserScan,
nav_msgs/Odometry, sensor_msgs/Imu and sensor_msgs/NavSatFix (to UTM, into the front-end's GPS
filter, the simulator's; ``messages.gps_reading`` says how its covariance becomes the filter's
HDOP), and to /tf_static for the laser mount (``base_link -> <the scan's frame_id>``), decodes
CDR with rosbags, and yields readings in stamp order:

- Readings wait in a bounded reorder buffer until every active high-rate stream (scan,
  odometry, IMU: those heard in the last second, or the last ``reorder_s`` if longer) has
  passed their stamp, or until they are ``reorder_s`` behind the newest stamp; a reading
  older than one already released is late: counted and dropped, never reordered in (the
  front-end takes readings in stamp order). Nothing is released before scans and odometry
  have both been heard or ``reorder_s`` of stamps have passed.
- A scan is released only with odometry at or after its stamp and at or before it within
  ``odom_gap_s`` (so the front-end interpolates, never extrapolates); a scan with no odometry
  that near is reported (counted, logged once a second) and skipped, never guessed.
- A scan before its mount is known waits for /tf_static (up to ``reorder_s``; the readings
  after it wait with it), then is skipped and counted.
- A bad message (CDR that does not decode, non-finite values) is counted with its reason.

``stats`` holds the counts and, per scan, the wall seconds from its sample's arrival to the
moment the front-end asked for the next reading (it had then updated the pose).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from agent.ros2 import messages as m
from agent.ros2.types import IMU, LASER_SCAN, NAV_SAT_FIX, ODOMETRY, TF_MESSAGE, typestore
from agent.sensors import Imu, LaserScan, Odometry, SensorReading
from agent.slam.options import GpsOptions

log = logging.getLogger(__name__)

ACTIVE_S = 1.0
"""A stream heard within this (robot seconds), or within ``reorder_s`` where that is longer,
holds the reorder buffer back: a stream that trails the others by less than the window the
user allows must not be passed by them and then dropped as late."""
ORDERED_STREAMS = ("scan", "odom", "imu")
"""The high-rate streams whose progress releases readings; a slow one (GPS at 1 Hz) would
hold every scan back for its period, so a GPS fix that arrives after the others have passed
its stamp is late (counted as ``late:gps``)."""
STARTING_STREAMS = {"scan", "odom"}
"""Until both have been heard (or ``reorder_s`` of stamps have passed) nothing is released:
one subscription's first sample can trail another's, and it would be late on arrival."""


@dataclass
class SourceStats:
    received: Counter = field(default_factory=Counter)
    released: Counter = field(default_factory=Counter)
    dropped: Counter = field(default_factory=Counter)
    """Why readings did not reach the front-end: ``late``, ``no_odometry``, ``no_mount``,
    ``decode:<topic>``, ``overflow``."""
    latency_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"received": dict(self.received), "released": dict(self.released),
                "dropped": dict(self.dropped), "scans_timed": len(self.latency_s)}


class ReorderBuffer:
    """Readings in, stamp-ordered readings out (no I/O, no threads; see the module doc)."""

    def __init__(self, reorder_s: float, odom_gap_s: float, max_queue: int,
                 stats: SourceStats | None = None) -> None:
        self.reorder_s, self.odom_gap_s, self.max_queue = reorder_s, odom_gap_s, max_queue
        self.stats = stats or SourceStats()
        self._heap: list[tuple[float, int, int, SensorReading, float]] = []
        self._seq = itertools.count()
        self._latest: dict[str, float] = {}
        self._released_at = -float("inf")
        self._odom: deque[Odometry] = deque(maxlen=64)  # released and pending odometry
        self._odom_stamps: deque[float] = deque(maxlen=4096)
        self.newest = -float("inf")
        self._first = float("inf")
        self.last_odometry: Odometry | None = None
        """The newest odometry handed to the front-end (its robot pose's odometry)."""

    def push(self, stream: str, reading: SensorReading, arrived: float) -> None:
        self.stats.received[stream] += 1
        if reading.stamp < self._released_at:
            self.stats.dropped["late" if stream in ORDERED_STREAMS else f"late:{stream}"] += 1
            return
        if len(self._heap) >= self.max_queue:
            heapq.heappop(self._heap)
            self.stats.dropped["overflow"] += 1
        rank = 0 if isinstance(reading, Odometry) else 1
        heapq.heappush(self._heap, (reading.stamp, rank, next(self._seq), reading, arrived))
        self.heard(stream, reading.stamp)
        if isinstance(reading, Odometry):
            self._odom_stamps.append(reading.stamp)

    def heard(self, stream: str, stamp: float) -> None:
        """``stream`` has a reading at ``stamp`` (pushed, or held outside until it can be)."""
        self._latest[stream] = max(self._latest.get(stream, -float("inf")), stamp)
        self.newest = max(self.newest, stamp)
        self._first = min(self._first, stamp)

    def _watermark(self) -> float:
        if (not STARTING_STREAMS <= self._latest.keys()
                and self.newest < self._first + self.reorder_s):
            return -float("inf")  # starting: a stream not heard yet may be on its way
        heard_since = self.newest - max(ACTIVE_S, self.reorder_s)
        active = [t for k, t in self._latest.items()
                  if k in ORDERED_STREAMS and t >= heard_since]
        return min(active) if active else -float("inf")

    def _odometry_around(self, stamp: float) -> bool | None:
        """True: odometry on both sides of ``stamp`` within the gap; False: never will be;
        None: not yet known."""
        before = any(stamp - self.odom_gap_s <= t <= stamp for t in self._odom_stamps)
        after = any(stamp <= t <= stamp + self.odom_gap_s for t in self._odom_stamps)
        if before and after:
            return True
        newest_odom = self._latest.get("odom", -float("inf"))
        if newest_odom > stamp + self.odom_gap_s or self.newest > stamp + self.reorder_s:
            return False
        return None

    def pop(self, final: bool = False) -> list[tuple[SensorReading, float]]:
        """Readings now due, in stamp order, each with its sample's arrival time (``final``:
        the stream ended, release everything)."""
        out = []
        mark = self._watermark()
        while self._heap:
            stamp, rank, _s, reading, arrived = self._heap[0]
            due = final or stamp <= mark or stamp <= self.newest - self.reorder_s
            if not due:
                break
            if isinstance(reading, LaserScan):
                near = self._odometry_around(stamp)
                if near is None and not final:
                    break
                if not near:
                    heapq.heappop(self._heap)
                    self.stats.dropped["no_odometry"] += 1
                    log.info("scan at %.3f s skipped: no odometry within %.2f s of it",
                             stamp, self.odom_gap_s)
                    continue
            heapq.heappop(self._heap)
            self._released_at = stamp
            if isinstance(reading, Odometry):
                self.last_odometry = reading
            self.stats.released[type(reading).__name__] += 1
            out.append((reading, arrived))
        return out


class RosSensorSource:
    """The live source: ``start(loop)``, then ``async for reading in source``; ``close()``."""

    def __init__(self, cfg: Any, session: Any = None, idle_end_s: float | None = None) -> None:
        self.cfg = cfg
        self._session = session
        self._own_session = session is None
        self.idle_end_s = idle_end_s
        """End the stream after this many wall seconds without a sample, once samples have
        come (tests, recordings); None = run until closed."""
        self.stats = SourceStats()
        self.buffer = ReorderBuffer(cfg.reorder_s, cfg.odom_gap_s, cfg.max_queue, self.stats)
        self._lock = threading.Lock()
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mounts: dict[str, tuple[float, float, float]] = {}
        self._pending_scans: list[tuple[Any, float]] = []
        self._last_sample = time.perf_counter()
        self._closed = False
        self.node = None
        self.odom_frame = "odom"
        """The robot's odometry frame, as its Odometry messages name it."""

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        from agent.ros2.node import RosNode, open_session

        c = self.cfg
        self._loop = loop
        self._wake = asyncio.Event()
        if self._session is None:
            self._session = open_session(c.connect, c.listen, c.mode)
        self.node = RosNode(self._session, c.domain, c.namespace,
                            (c.node or "magicmap_sensors"), c.key_mapping)
        anyh = c.any_type_hash
        self.node.subscribe(c.tf_static_topic, TF_MESSAGE, self._on_tf, latched=True,
                            any_hash=anyh)
        for stream, topic, msgtype in (("odom", c.odom_topic, ODOMETRY),
                                       ("imu", c.imu_topic, IMU),
                                       ("scan", c.scan_topic, LASER_SCAN),
                                       ("gps", c.gps_topic, NAV_SAT_FIX)):
            self.node.subscribe(topic, msgtype, self._sample(stream, msgtype), any_hash=anyh)

    # -------------------------------------------------------------- Zenoh threads
    def _sample(self, stream: str, msgtype: str):
        ts = typestore()

        def on(data: bytes, _att, _key: str) -> None:
            arrived = time.perf_counter()
            heading = None
            try:
                msg = ts.deserialize_cdr(data, msgtype)
                if stream == "odom":
                    reading: Any = m.odom_reading(msg)
                    self.odom_frame = msg.header.frame_id or "odom"
                elif stream == "imu":
                    reading = m.imu_reading(msg)
                    heading = m.compass_reading(msg) if self.cfg.compass_from_imu else None
                elif stream == "gps":
                    g = GpsOptions()
                    reading = m.gps_reading(msg, g.sigma_per_hdop, g.min_satellites,
                                            self.cfg.utm_zone)
                else:
                    reading = msg  # decoded once its mount is known
            except Exception as exc:  # noqa: BLE001 - a bad sample is counted, never fatal
                with self._lock:
                    self.stats.dropped[f"decode:{stream}"] += 1
                log.debug("bad %s sample: %s", stream, exc)
                return
            with self._lock:
                self._last_sample = arrived
                if stream == "scan":
                    self._pending_scans.append((reading, arrived))
                    self._scans_with_mounts()
                else:
                    self.buffer.push(stream, reading, arrived)
                    if stream == "imu" and heading is not None:
                        self.buffer.push("compass", heading, arrived)
            self._notify()

        return on

    def _on_tf(self, data: bytes, _att, _key: str) -> None:
        try:
            msg = typestore().deserialize_cdr(data, TF_MESSAGE)
            mounts = {tf.child_frame_id: m.planar(tf) for tf in msg.transforms
                      if tf.header.frame_id == self.cfg.base_frame}
        except Exception:  # noqa: BLE001
            with self._lock:
                self.stats.dropped["decode:tf_static"] += 1
            return
        with self._lock:
            self._mounts.update(mounts)
            self._scans_with_mounts()
        self._notify()

    def _scans_with_mounts(self) -> None:
        """Under the lock: scans whose mount is known go into the buffer; those waiting longer
        than ``reorder_s`` of robot time for one are skipped (counted)."""
        keep = []
        for msg, arrived in self._pending_scans:
            stamp = m.from_time(msg.header.stamp)
            mount = self._mounts.get(msg.header.frame_id)
            if msg.header.frame_id == self.cfg.base_frame:
                mount = (0.0, 0.0, 0.0)
            if mount is None:
                if self.buffer.newest > stamp + self.cfg.reorder_s:
                    self.stats.dropped["no_mount"] += 1
                else:
                    keep.append((msg, arrived))
                    self.buffer.heard("scan", stamp)  # the others wait for it
                continue
            try:
                scan = m.scan_reading(msg, mount)
            except ValueError:
                self.stats.dropped["decode:scan"] += 1
                continue
            self.buffer.push("scan", scan, arrived)
        self._pending_scans = keep

    def _notify(self) -> None:
        if self._loop is not None and self._wake is not None and not self._closed:
            self._loop.call_soon_threadsafe(self._wake.set)

    # -------------------------------------------------------------- event loop
    def __aiter__(self):
        return self._readings()

    async def _readings(self):
        assert self._wake is not None, "start(loop) first"
        while not self._closed:
            with self._lock:
                due = self.buffer.pop()
                idle = time.perf_counter() - self._last_sample
            if not due:
                if (self.idle_end_s is not None and idle > self.idle_end_s
                        and sum(self.stats.received.values())):
                    break
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), 0.1)
                except TimeoutError:
                    pass
                continue
            for reading, arrived in due:
                yield reading
                if isinstance(reading, LaserScan):  # the consumer asks again: pose updated
                    self.stats.latency_s.append(time.perf_counter() - arrived)
        with self._lock:
            rest = self.buffer.pop(final=True)
        for reading, _arrived in rest:
            yield reading

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.node is not None:
            self.node.close()
        if self._own_session and self._session is not None:
            self._session.close()


__all__ = ["Imu", "ReorderBuffer", "RosSensorSource", "SourceStats"]
