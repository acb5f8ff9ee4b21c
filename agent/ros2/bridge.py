"""The agent's ROS side at run time: the ROS session, node and output loop (``[ros2]``).

``RosOutputLoop(agent).run()`` opens a Zenoh session of its own to the ROS router (the fleet's
session keeps its own settings), declares the node, and at ``publish_rate_hz`` (agent clock)
publishes the global map when its revision changed, and the robots, their transforms and the
constraint graph. The map is rendered by the agent's own cached ``global_map()`` (the one its
map queries answer with), so ``/map`` and ``magicmap query map --format raw`` agree.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

import numpy as np

from agent.geometry import compose, inverse

log = logging.getLogger(__name__)


def node_name(agent_id: str, configured: str | None) -> str:
    name = configured or f"magicmap_{agent_id}"
    return "".join(c if c.isalnum() or c == "_" else "_" for c in name)


class RosOutputLoop:
    def __init__(self, agent: Any) -> None:
        self.agent = agent
        self.cfg = agent.cfg.ros2
        self.output = None
        self.published_versions = 0
        self.publish_s: list[float] = []

    async def run(self) -> None:
        from agent.ros2.node import RosNode, open_session
        from agent.ros2.output import FleetOutput, OutputOptions

        c = self.cfg
        session = await asyncio.to_thread(open_session, c.connect, c.listen, c.mode)
        try:
            node = RosNode(session, c.domain, c.namespace, node_name(self.agent.id, c.node),
                           c.key_mapping)
            self.output = FleetOutput(node, OutputOptions(map_topic=c.map_topic))
            log.info("%s: ROS 2 output on domain %d via %s (%s keys)", self.agent.id, c.domain,
                     c.connect, c.key_mapping)
            period = 1.0 / c.publish_rate_hz
            last_version = None
            next_t = self.agent.clock.now()
            while True:
                next_t += period
                await self.agent.clock.sleep_until(next_t)
                last_version = self.step(last_version)
        finally:
            with contextlib.suppress(Exception):
                if self.output is not None:
                    self.output.close()
            await asyncio.to_thread(session.close)

    def step(self, last_version: Any) -> Any:
        """One publication round; returns the map version now published (the identity of the
        agent's cached map: ``global_map()`` renders anew only when the map changed)."""
        a = self.agent
        now = a.clock.now()
        poses = a.graph.poses()
        if any(sid in poses for sid in a.graph.submaps):
            gmap = a.global_map()  # the same object until the map's revision changes
            version = gmap  # held, so it stays the one compared against
            if version is not last_version:
                t0 = time.perf_counter()
                self.output.publish_map(gmap.r, gmap.origin, gmap.resolution, now)
                self.publish_s.append(time.perf_counter() - t0)
                self.published_versions += 1
                last_version = version
        robots = {}
        own = a.id if a.cfg.agent.role == "robot" else None
        for name, rp in getattr(a, "robot_poses", {}).items():
            if rp.submap in poses and name != own:
                robots[name] = (poses[rp.submap], np.asarray(rp.pose, dtype=np.float64))
        src = getattr(a, "ros2_source", None)
        if getattr(a, "slam", None) is not None and a.cfg.agent.role == "robot":
            sid, local = a.slam.current_pose()  # a robot publishing its own pose, live
            odo = src.buffer.last_odometry if src is not None else None
            if sid in poses and odo is not None:
                # its own TF tree: map -> odom, under the driver's odom -> base_link
                base = compose(poses[sid], np.asarray(local, dtype=np.float64))
                self.output.publish_map_to_odom(now, src.odom_frame,
                                                compose(base, inverse(np.asarray(odo.pose))))
            elif sid in poses:
                robots[a.id] = (poses[sid], np.asarray(local, dtype=np.float64))
        edges = [(kind, f, t) for _eid, kind, f, t in a.graph.edge_list()]
        self.output.publish_fleet(now, robots, poses, edges)
        return last_version



