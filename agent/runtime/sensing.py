"""A robot's sensor readings fed to its front-end on the agent's clock (docs/agent.md).

Readings are due at their stamp plus an offset (0 for the simulator on a simulated clock, so
every robot of a fleet runs on one time line; else the first reading's lag). Behind the clock,
the loop still yields every :data:`SLICE_S` wall seconds so sending and receiving never
starve. A restarted robot skips the readings of the time it was down.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterable, AsyncIterator, Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from agent.clock import Clock
from agent.config import AgentConfig
from agent.slam.odometry_offset import OdometryRestamper
from agent.slam.options import LocalSlamOptions
from protocol.submap import SubmapId

log = logging.getLogger("agent.runtime.agent")

#: wall seconds of sensor processing between yields to the event loop when running behind
SLICE_S = 0.02
#: robot seconds between the trajectory samples an agent records for its report
TRAJECTORY_PERIOD_S = 1.0


def make_slam(robot: str, datum: tuple[float, float], first_seq: int,
              options: LocalSlamOptions):
    """The front-end with ``options``, numbering submaps from ``first_seq`` (one past the
    highest this robot ever made, from its store), so a restarted robot never reuses a
    submap id."""
    from agent.slam import LocalSlam

    slam = LocalSlam(robot=robot, options=options, datum=datum)
    if first_seq > 0:
        # LocalSlam has no first-sequence option yet; its open submap is numbered by
        # ``_seq`` (see agent/slam/frontend.py), which nothing has used before the first
        # reading, so renumbering here is safe. Asked the front-end owner for an option.
        slam._seq = first_seq
        log.info("%s: resuming submap numbering at %d", robot, first_seq)
    return slam


def make_front_end(cfg: AgentConfig, first_seq: int
                   ) -> tuple[object, OdometryRestamper | None]:
    """The front-end of a host's sensors (``cfg.sensors.front_end_profile()``; see
    :func:`make_slam`) and, where that profile re-stamps odometry, the re-stamper."""
    from agent.replay.profile import load_profile

    profile = load_profile(cfg.sensors.front_end_profile())
    slam = make_slam(cfg.agent.id, tuple(cfg.fleet.datum), first_seq, profile.slam)
    return slam, profile.restamper()


@dataclass
class SensorLoop:
    """Feeds readings to ``slam``; events go to ``produce``, poses to ``publish_pose``."""

    slam: object
    clock: Clock
    sim_paced: bool
    pose_period: float
    produce: Callable[[object], None]
    after_reading: Callable[[], None]
    publish_pose: Callable[[SubmapId, np.ndarray], None]
    stopped: Callable[[], bool]
    trajectory: list[tuple[float, str, int, float, float, float]] = field(default_factory=list)
    restamper: OdometryRestamper | None = None
    """Re-stamps the source's odometry before ``slam`` sees it (:func:`restamped`)."""

    async def run(self, source: Iterable | AsyncIterable) -> bool:
        """Until the source ends (True) or ``stopped()`` (False). A live (async) source is
        processed as it comes, never held to the clock."""
        offset: float | None = 0.0 if self.sim_paced else None
        resume_after = self.clock.now() if self.sim_paced else -np.inf
        next_traj = next_pose = -np.inf
        slice_start = time.perf_counter()
        live = hasattr(source, "__aiter__")
        if self.restamper is not None:
            source = restamped(source, self.restamper)
        async for reading in _readings(source):
            if reading.stamp < resume_after - 0.05:
                continue  # restarted mid-run: the robot's sensors were off while it was down
            if offset is None:
                offset = self.clock.now() - reading.stamp
            due = reading.stamp + offset
            if not live and due > self.clock.now():
                await self.clock.sleep_until(due)
                slice_start = time.perf_counter()
            elif time.perf_counter() - slice_start > SLICE_S:
                await asyncio.sleep(0)  # behind the clock: still let the loop send and receive
                slice_start = time.perf_counter()
            if self.stopped():
                return False
            for event in self.slam.add(reading):
                self.produce(event)
            self.after_reading()
            if reading.stamp >= next_traj or reading.stamp >= next_pose:
                sid, local = self.slam.current_pose()
                if reading.stamp >= next_traj:
                    self.trajectory.append((float(reading.stamp), sid.robot, int(sid.seq),
                                            *map(float, local)))
                    next_traj = reading.stamp + TRAJECTORY_PERIOD_S
                if reading.stamp >= next_pose:
                    self.publish_pose(sid, np.asarray(local, dtype=np.float64))
                    next_pose = reading.stamp + self.pose_period
        rs = self.restamper
        if rs is not None and rs.changes:
            log.info("%s: odometry re-stamped %+.3f s against the laser (%d changes, %d "
                     "odometry readings dropped at them)", self.slam.robot, rs.offset,
                     len(rs.changes), rs.dropped)
        return True


def restamped(source: Iterable | AsyncIterable, restamper: OdometryRestamper
              ) -> Iterable | AsyncIterable:
    """``source`` with its odometry re-stamped by ``restamper`` (sync stays sync, so a log
    is still paced to the clock; a live source stays live)."""
    if not hasattr(source, "__aiter__"):
        return restamper.restamp(source)

    async def live() -> AsyncIterator:
        async for reading in source:
            for r in restamper.push(reading):
                yield r
        for r in restamper.flush():
            yield r

    return live()


async def _readings(source: Iterable | AsyncIterable) -> AsyncIterator:
    """The readings of a source, sync (simulator, logs) or async (live ROS topics)."""
    if hasattr(source, "__aiter__"):
        async for reading in source:
            yield reading
    else:
        for reading in source:
            yield reading
