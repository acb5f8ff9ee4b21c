"""End to end over real Zenoh sessions on loopback, as a ROS 2 system would run it: a router
(standing in for rmw_zenohd), a stand-in robot publishing a recorded Intel slice as rmw_zenoh
does (CDR, attachment, liveliness, latched /tf_static), a magicmap agent with
``sensors.source = "ros2"`` mapping it live and publishing the map, and a subscriber that reads
``/map``, ``/tf`` and the markers as an rmw_zenoh subscriber does."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from agent.config import parse_config
from agent.demo.observer import FleetObserver
from agent.demo.report import decode_raw_map
from agent.geometry import compose
from agent.io.carmen import read_carmen
from agent.replay.profile import load_profile
from agent.ros2 import liveliness as lv
from agent.ros2.messages import planar, ros_occupancy
from agent.ros2.node import RosNode, open_session
from agent.ros2.player import play
from agent.ros2.types import MARKER_ARRAY, OCCUPANCY_GRID, TF_MESSAGE, typestore
from agent.runtime.agent import Agent
from agent.sensors import LaserScan, Odometry
from tests.support.transport_helpers import free_port, unique_fleet

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self.lock = threading.Lock()

    def __call__(self, data, att, key) -> None:
        with self.lock:
            self.items.append((data, att))

    def last(self):
        with self.lock:
            return self.items[-1] if self.items else None


def _until(pred, timeout: float, step: float = 0.2):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(step)
    return pred()


def _slice(datasets, seconds: float) -> list:
    first, out = None, []
    for r in read_carmen(datasets / "carmen" / "intel.clf.gz"):
        first = r.stamp if first is None else first
        if r.stamp >= first + seconds:
            break
        out.append(r)
    return out


def test_standin_robot_mapped_live_and_read_back_as_ros(datasets, tmp_path) -> None:
    router_port, fleet_port = free_port(), free_port()
    router = open_session(connect=[], listen=[f"tcp/127.0.0.1:{router_port}"], mode="router")
    to_router = [f"tcp/127.0.0.1:{router_port}"]
    cfg = parse_config({
        "fleet": {"name": unique_fleet()}, "agent": {"id": "r1", "role": "robot"},
        "sensors": {"source": "ros2"},
        # reorder_s 3 s (the player stamps with wall time): on a loaded 2-core CI machine the
        # Zenoh threads that decode the samples can trail by a second; the benchmark measures
        # drops at the default 0.2 s
        "ros2": {"connect": to_router, "publish": True, "end_after_idle_s": 3.0,
                 "reorder_s": 3.0},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{fleet_port}"], "multicast_scouting": False},
        "store": {"path": str(tmp_path / "r1.sqlite")},
        "security": {"insecure": True},  # a closed test bench on loopback
    })
    agent = Agent(cfg)
    loop = asyncio.new_event_loop()
    runner = threading.Thread(target=lambda: loop.run_until_complete(agent.run()), daemon=True)
    viewer_s = open_session(connect=to_router)
    robot_s = open_session(connect=to_router)
    try:
        runner.start()
        viewer = RosNode(viewer_s, 0, "/", "viewer")
        tf, markers, maps = Inbox(), Inbox(), Inbox()
        viewer.subscribe("/tf", TF_MESSAGE, tf)
        viewer.subscribe("/magicmap/graph", MARKER_ARRAY, markers)

        def agent_endpoints():
            toks = [lv.parse(str(r.ok.key_expr))
                    for r in viewer_s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
            return {(t.kind, t.topic) for t in toks if t.node.startswith("magicmap_")}

        seen = _until(lambda: {("MS", "/scan"), ("MS", "/odom"), ("MP", "/map")}
                      <= agent_endpoints(), 60.0)
        assert seen, f"the agent's ROS endpoints never showed: {agent_endpoints()}"
        readings = _slice(datasets, 90.0)
        sent = play(RosNode(robot_s, 0, "/", "standin_robot"), readings, speed=4.0)
        assert sent["scan"] == sum(isinstance(r, LaserScan) for r in readings) > 150
        assert _until(lambda: agent.sensors_done, 60.0), "the live source never ended"
        stats = agent.ros2_source.stats
        # nothing dropped: every scan and odometry sample reached the front-end
        assert dict(stats.dropped) == {}, stats.as_dict()
        assert stats.released["LaserScan"] == sent["scan"]
        assert stats.released["Odometry"] == sum(isinstance(r, Odometry) for r in readings)
        assert len(agent.graph.submaps) >= 2
        # a real robot's agent runs the real-data front-end, as `magicmap replay` does
        assert agent.slam.options == load_profile("carmen").slam
        # a late subscriber gets the latest map; it equals the agent's map query, cell for cell
        viewer.subscribe("/map", OCCUPANCY_GRID, maps, latched=True)
        ts = typestore()
        with FleetObserver(cfg.fleet.name, [f"tcp/127.0.0.1:{fleet_port}"]) as obs:
            def same():
                last = maps.last()
                raw = decode_raw_map(obs.map("r1", {"format": "raw", "channel": "r"}, 10.0))
                if last is None or raw is None:
                    return None
                grid = ts.deserialize_cdr(last[0], OCCUPANCY_GRID)
                cells = np.asarray(grid.data).reshape(grid.info.height, grid.info.width)
                ok = (cells.shape == raw.r.shape and np.array_equal(cells, ros_occupancy(raw.r))
                      and grid.info.origin.position.x == pytest.approx(raw.origin[0]))
                return (grid, last[1]) if ok else None

            got = _until(same, 60.0, step=1.0)
        assert got, "the /map never equalled the map query"
        grid, att = got
        assert att is not None and att.sequence_number >= 1
        assert (np.asarray(grid.data) == 100).sum() > 100  # walls were mapped
        # the robot's own TF tree: map -> odom (its driver's frame), so that odom -> base_link
        # composed under it puts the robot where magicmap's map has it
        def map_odom_agrees():
            """The last /tf agrees with the agent's pose now (the output loop publishes at its
            rate: an optimisation after one round shows in the next)."""
            with tf.lock:
                received = list(tf.items)
            tfs = [t for data, _ in received
                   for t in ts.deserialize_cdr(data, TF_MESSAGE).transforms]
            frames = {(t.header.frame_id, t.child_frame_id) for t in tfs}
            assert frames <= {("map", "odom")}, frames
            if not tfs:
                return None
            sid, local = agent.slam.current_pose()
            in_map = compose(agent.graph.poses()[sid], local)
            odo = agent.ros2_source.buffer.last_odometry
            return bool(np.abs(compose(planar(tfs[-1]), odo.pose) - in_map).max() <= 1e-4)

        assert _until(map_odom_agrees, 30.0, step=0.5), \
            "map -> odom composed with odometry never put the robot where the agent's map has it"

        def markers_cover_the_graph():
            mk = ts.deserialize_cdr(markers.last()[0], MARKER_ARRAY)
            return len(mk.markers[0].points) == len(agent.graph.poses())

        assert _until(markers_cover_the_graph, 30.0, step=0.5)
    finally:
        loop.call_soon_threadsafe(agent.stop)
        runner.join(30)
        robot_s.close()
        viewer_s.close()
        router.close()
