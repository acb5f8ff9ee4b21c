"""The map and fleet as ROS 2 topics over real Zenoh sessions on loopback, read the way an
rmw_zenoh subscriber reads them (CDR through rosbags, attachment, liveliness, transient local)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agent.ros2 import liveliness as lv
from agent.ros2.messages import ros_occupancy
from agent.ros2.node import RosNode, open_session
from agent.ros2.output import FleetOutput, changed_tiles
from agent.ros2.types import GRID_UPDATE, MARKER_ARRAY, OCCUPANCY_GRID, TF_MESSAGE, typestore
from protocol.submap import UNKNOWN
from tests.support.transport_helpers import free_port

pytestmark = pytest.mark.timeout(120)


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self.cv = threading.Condition()

    def __call__(self, data, att, key) -> None:
        with self.cv:
            self.items.append((data, att, key))
            self.cv.notify_all()

    def wait(self, n: int, timeout: float = 20.0) -> list:
        end = time.monotonic() + timeout
        with self.cv:
            while len(self.items) < n and time.monotonic() < end:
                self.cv.wait(0.1)
            return list(self.items)


def _map(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.full((150, 210), UNKNOWN, dtype=np.uint8)
    r[20:120, 10:200] = rng.integers(0, 256, (100, 190), dtype=np.uint8)
    return r


@pytest.fixture
def sessions():
    port = free_port()
    a = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    yield a, b
    b.close()
    a.close()


def test_tiles_that_changed() -> None:
    old = np.zeros((100, 130), np.int8)
    new = old.copy()
    new[70, 129] = 5
    new[3, 3] = 1
    assert changed_tiles(old, new, 64) == [(0, 0, 64, 64), (64, 128, 36, 2)]


def test_map_tf_markers_and_a_late_subscriber(sessions) -> None:
    pub_s, sub_s = sessions
    out = FleetOutput(RosNode(pub_s, 0, "/", "magicmap_gcs"))
    ts = typestore()
    early = Inbox()
    reader = RosNode(sub_s, 0, "/", "reader")
    reader.subscribe("/tf", TF_MESSAGE, early)
    markers = Inbox()
    reader.subscribe("/magicmap/graph", MARKER_ARRAY, markers)
    updates = Inbox()
    reader.subscribe("/map_updates", GRID_UPDATE, updates)
    time.sleep(1.0)  # subscriptions reach the publisher's session (discovery)
    r1, r2 = _map(0), _map(0)
    r2[30:40, 100:110] = 255
    out.publish_map(r1, (-5.0, -3.0), 0.1, 100.0)
    out.publish_map(r2, (-5.0, -3.0), 0.1, 101.0)
    out.publish_fleet(101.0, {"r1": (np.array([1.0, 2.0, 0.5]), np.array([0.5, 0.0, 0.1]))},
                      {"a": np.zeros(3), "b": np.array([4.0, 0.0, 0.0])},
                      [("odometry", "a", "b")])
    # a subscriber that joins after both maps were sent still gets the latest (the cache)
    late = Inbox()
    reader.subscribe("/map", OCCUPANCY_GRID, late, latched=True)
    got = late.wait(1)
    assert got, "the late subscriber got no /map"
    data, att, key = got[-1]
    assert key.startswith("0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d348150")
    grid = ts.deserialize_cdr(data, OCCUPANCY_GRID)
    assert (grid.info.width, grid.info.height) == (210, 150)
    assert grid.info.origin.position.x == -5.0 and grid.header.frame_id == "map"
    np.testing.assert_array_equal(np.asarray(grid.data).reshape(150, 210), ros_occupancy(r2))
    assert att is not None and att.sequence_number == 2 and len(att.source_gid) == 16
    # the change went out as one tile update, cell for cell
    ups = updates.wait(1)
    assert len(ups) == 1
    u = ts.deserialize_cdr(ups[0][0], GRID_UPDATE)
    assert (u.x, u.y, u.width, u.height) == (64, 0, 64, 64)
    np.testing.assert_array_equal(np.asarray(u.data).reshape(64, 64),
                                  ros_occupancy(r2[0:64, 64:128]))
    tf = ts.deserialize_cdr(early.wait(1)[0][0], TF_MESSAGE)
    frames = [(t.header.frame_id, t.child_frame_id) for t in tf.transforms]
    assert frames == [("map", "r1/odom"), ("r1/odom", "r1/base_link")]
    assert tf.transforms[0].transform.translation.x == 1.0
    mk = ts.deserialize_cdr(markers.wait(1)[0][0], MARKER_ARRAY)
    assert [k.ns for k in mk.markers] == ["magicmap_submaps", "magicmap_constraints"]
    assert len(mk.markers[1].points) == 2
    # the graph as `ros2 topic list` sees it: the node and its publishers
    toks = [lv.parse(str(rep.ok.key_expr))
            for rep in sub_s.liveliness().get("@ros2_lv/0/**", timeout=5.0) if rep.ok]
    mine = {(t.kind, t.topic, t.msgtype, t.qos) for t in toks if t.node == "magicmap_gcs"}
    assert ("NN", None, None, None) in mine
    assert ("MP", "/map", OCCUPANCY_GRID, lv.QOS_LATCHED) in mine
    assert ("MP", "/r1/pose", "geometry_msgs/msg/PoseStamped", lv.QOS_DEFAULT) in mine
    assert ("MP", "/tf", TF_MESSAGE, lv.QOS_DEFAULT) in mine
    reader.close()
    out.close()


def test_live_source_takes_zenoh_bridge_ros2dds_keys(sessions) -> None:
    """With ``key_mapping = "bridge"`` the source reads plain topic keys (``r1/scan``) with no
    attachment, as zenoh-bridge-ros2dds forwards a DDS robot's topics."""
    import asyncio

    from agent.config import Ros2Config
    from agent.ros2 import messages as m
    from agent.ros2.source import RosSensorSource
    from agent.ros2.types import LASER_SCAN, ODOMETRY
    from agent.sensors import LaserScan, Odometry

    agent_s, robot_s = sessions
    ts = typestore()
    cfg = Ros2Config(key_mapping="bridge", namespace="r1")

    async def main() -> list:
        src = RosSensorSource(cfg, session=agent_s, idle_end_s=1.0)
        src.start(asyncio.get_running_loop())
        await asyncio.sleep(1.0)
        tf = m.tf_message([m.transform(9.0, "base_link", "laser", (0.2, 0.0, 0.0))])
        robot_s.put("tf_static", bytes(ts.serialize_cdr(tf, TF_MESSAGE)))
        await asyncio.sleep(0.3)
        for k in range(5):
            t = 10.0 + 0.1 * k
            robot_s.put("r1/odom", bytes(ts.serialize_cdr(m.odom_msg(Odometry(t, (t, 0, 0))),
                                                          ODOMETRY)))
            if k in (1, 3):
                scan = LaserScan(t + 0.01, np.ones(30, np.float32), -1.0, 0.05, 20.0)
                robot_s.put("r1/scan", bytes(ts.serialize_cdr(m.scan_msg(scan), LASER_SCAN)))
            await asyncio.sleep(0.02)
        got = [r async for r in src]
        src.close()
        return got

    got = asyncio.run(main())
    scans = [r for r in got if isinstance(r, LaserScan)]
    assert [round(s.stamp, 2) for s in scans] == [10.11, 10.31]
    assert scans[0].sensor_pose == (0.2, 0.0, 0.0)
    assert sum(isinstance(r, Odometry) for r in got) == 5
    assert [r.stamp for r in got] == sorted(r.stamp for r in got)


def test_demo_ros2_turns_the_gcs_output_on(tmp_path) -> None:
    """``magicmap demo --ros2``: the GCS's written host config publishes ROS topics; it reads
    back from TOML as written (the demo's processes load it)."""
    from agent.config import dump_config, load_config, parse_config
    from agent.demo.demo import with_ros2

    gcs = parse_config({"agent": {"id": "gcs", "role": "gcs", "master": True},
                        "security": {"insecure": True}})
    assert not gcs.ros2_publishes()
    on = with_ros2(gcs, {"connect": ["tcp/127.0.0.1:7447"]})
    path = tmp_path / "gcs.toml"
    path.write_text(dump_config(on))
    back = load_config(path)
    assert back.ros2_publishes() and back.ros2.connect == ["tcp/127.0.0.1:7447"]
    assert back.ros2.domain == 0 and back.ros2.key_mapping == "rmw_zenoh"
    robot = parse_config({"agent": {"id": "r1", "role": "robot"}, "sensors": {"source": "ros2"},
                          "security": {"insecure": True}})
    assert not robot.ros2_publishes()  # a robot reads its topics; the GCS publishes the map


def test_cli_lists_the_graph_and_plays_a_bag(tmp_path, capsys) -> None:
    """``magicmap ros2 topics`` sees a node's tokens; ``magicmap ros2 play`` publishes a bag
    live that a subscriber decodes."""
    from agent.cli import main
    from agent.ros2.bags import write_bag
    from agent.ros2.types import LASER_SCAN
    from agent.sensors import LaserScan, Odometry

    port = free_port()
    router = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"], mode="router")
    s = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        out = FleetOutput(RosNode(s, 0, "/", "magicmap_gcs"))
        got = Inbox()
        RosNode(s, 0, "/r9", "listener").subscribe("scan", LASER_SCAN, got)
        time.sleep(1.0)
        ep = ["--connect", f"tcp/127.0.0.1:{port}"]
        assert main(["ros2", "topics", *ep]) == 0
        text = capsys.readouterr().out
        assert "node /magicmap_gcs" in text and "/map [nav_msgs/msg/OccupancyGrid] pub" in text
        assert "/r9/scan [sensor_msgs/msg/LaserScan] sub" in text
        rs = []
        for k in range(6):
            rs.append(Odometry(5.0 + 0.1 * k, (0.1 * k, 0.0, 0.0)))
            rs.append(LaserScan(5.0 + 0.1 * k, np.ones(20, np.float32), -1.0, 0.1, 10.0))
        write_bag(rs, tmp_path / "bag")
        assert main(["ros2", "play", str(tmp_path / "bag"), "--namespace", "r9",
                     "--speed", "5", *ep]) == 0
        assert "scan 6" in capsys.readouterr().out
        scans = got.wait(6)
        assert len(scans) == 6
        assert len(typestore().deserialize_cdr(scans[0][0], LASER_SCAN).ranges) == 20
        out.close()
    finally:
        s.close()
        router.close()
