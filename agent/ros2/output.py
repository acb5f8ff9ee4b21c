"""The fleet's map and state as ROS 2 topics (what rviz, Nav2 and ``ros2 topic echo`` read).

- ``/map`` (nav_msgs/OccupancyGrid, transient local: a subscriber that joins late gets the
  latest map from the publisher's cache), the whole global map at each new revision;
- ``/map_updates`` (map_msgs/OccupancyGridUpdate), one message per changed tile of
  ``tile`` x ``tile`` cells when the map's extent is unchanged (rviz's map display applies
  them);
- ``/tf`` (tf2_msgs/TFMessage): ``map -> <robot>/odom`` and ``<robot>/odom -> <robot>/base_link``
  for each robot. magicmap's ``<robot>/odom`` is the frame of the robot's current submap:
  ``map -> <robot>/odom`` is that submap's optimised pose (it jumps when the graph corrects,
  as a localiser's ``map -> odom`` does), ``<robot>/odom -> <robot>/base_link`` the robot's
  pose in it;
- ``/<robot>/pose`` (geometry_msgs/PoseStamped in ``map``);
- ``/magicmap/graph`` (visualization_msgs/MarkerArray): submaps and constraints.

No I/O of its own beyond the :class:`~agent.ros2.node.RosNode` it is given.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose
from agent.ros2 import messages as m
from agent.ros2.node import RosNode, RosPublisher
from agent.ros2.types import (
    GRID_UPDATE,
    MARKER_ARRAY,
    OCCUPANCY_GRID,
    POSE_STAMPED,
    TF_MESSAGE,
)


@dataclass(frozen=True)
class OutputOptions:
    map_topic: str = "/map"
    updates_topic: str = "/map_updates"
    tf_topic: str = "/tf"
    markers_topic: str = "/magicmap/graph"
    pose_topic: str = "pose"
    """Per robot, under the robot's name: ``/<robot>/pose``."""
    frame: str = "map"
    tile: int = 64
    """Cells per side of an OccupancyGridUpdate tile."""


def changed_tiles(old: NDArray[np.int8], new: NDArray[np.int8], tile: int
                  ) -> list[tuple[int, int, int, int]]:
    """``(row0, col0, rows, cols)`` of every ``tile``-cell block where ``new`` differs from
    ``old`` (same shape), clipped to the grid; vectorised over blocks."""
    h, w = new.shape
    th, tw = -(-h // tile), -(-w // tile)
    diff = np.zeros((th * tile, tw * tile), dtype=bool)
    diff[:h, :w] = old != new
    blocks = diff.reshape(th, tile, tw, tile).any(axis=(1, 3))
    out = []
    for by, bx in zip(*np.nonzero(blocks), strict=True):
        r0, c0 = int(by) * tile, int(bx) * tile
        out.append((r0, c0, min(tile, h - r0), min(tile, w - c0)))
    return out


class FleetOutput:
    """Publishes the map, the robots and the graph on ``node``'s session."""

    def __init__(self, node: RosNode, options: OutputOptions | None = None) -> None:
        self.node = node
        self.o = options or OutputOptions()
        self.map_pub = node.publisher(self.o.map_topic, OCCUPANCY_GRID, latched=True)
        self.updates_pub = node.publisher(self.o.updates_topic, GRID_UPDATE)
        self.tf_pub = node.publisher(self.o.tf_topic, TF_MESSAGE)
        self.markers_pub = node.publisher(self.o.markers_topic, MARKER_ARRAY)
        self.pose_pubs: dict[str, RosPublisher] = {}
        self._last: tuple[tuple[int, int], tuple[float, float], float, Any] | None = None
        self.maps = 0
        self.updates = 0
        self.last_publish_s = 0.0

    def publish_map(self, r: NDArray[np.uint8], origin: tuple[float, float],
                    resolution: float, stamp: float) -> dict[str, float]:
        """Publish R (rows growing with y) as ``/map`` and, when only cells changed, the changed
        tiles on ``/map_updates``. Returns the seconds spent converting and sending."""
        t0 = time.perf_counter()
        msg = m.occupancy_grid(r, origin, resolution, stamp, self.o.frame)
        data = msg.data.reshape(r.shape)
        t1 = time.perf_counter()
        self.map_pub.put(msg)
        t2 = time.perf_counter()
        last = self._last
        same = (last is not None and last[0] == r.shape and last[1] == tuple(origin)
                and last[2] == resolution)
        if same:
            for r0, c0, h, w in changed_tiles(last[3], data, self.o.tile):
                self.updates_pub.put(m.grid_update(r[r0:r0 + h, c0:c0 + w], c0, r0, stamp,
                                                   self.o.frame))
                self.updates += 1
        self._last = (r.shape, tuple(origin), resolution, data)
        self.maps += 1
        t3 = time.perf_counter()
        self.last_publish_s = t3 - t0
        return {"convert_s": t1 - t0, "map_put_s": t2 - t1, "updates_s": t3 - t2,
                "total_s": t3 - t0}

    def publish_fleet(self, stamp: float,
                      robots: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
                      nodes: dict[Any, NDArray[np.float64]],
                      edges: list[tuple[str, Any, Any]]) -> None:
        """``robots[name] = (global pose of its current submap, its pose in that submap)``;
        ``nodes`` the submaps' global poses, ``edges`` ``(kind, from, to)`` constraints."""
        tfs = []
        for name, (submap_pose, local) in sorted(robots.items()):
            odom, base = f"{name}/odom", f"{name}/base_link"
            tfs.append(m.transform(stamp, self.o.frame, odom, tuple(submap_pose)))
            tfs.append(m.transform(stamp, odom, base, tuple(local)))
            pub = self.pose_pubs.get(name)
            if pub is None:
                pub = self.node.publisher(f"/{name}/{self.o.pose_topic.strip('/')}",
                                          POSE_STAMPED)
                self.pose_pubs[name] = pub
            pub.put(m.pose_stamped(stamp, self.o.frame,
                                   tuple(compose(np.asarray(submap_pose), np.asarray(local)))))
        if tfs:
            self.tf_pub.put(m.tf_message(tfs))
        self.markers_pub.put(m.graph_markers(stamp, nodes, edges, self.o.frame))

    def publish_map_to_odom(self, stamp: float, odom_frame: str,
                            pose: NDArray[np.float64]) -> None:
        """On a robot: ``map -> <its odometry frame>``, the correction that puts the robot's own
        ``odom -> base_link`` (from its driver) where magicmap's map has it."""
        self.tf_pub.put(m.tf_message([m.transform(stamp, self.o.frame, odom_frame,
                                                  tuple(pose))]))

    def close(self) -> None:
        self.node.close()
