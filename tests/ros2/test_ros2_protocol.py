"""rmw_zenoh's formats: type hashes, topic keys, liveliness tokens and the attachment, checked
against values that rmw_zenoh and its users print (quoted from the stored ros2/rmw_zenoh
sources and from published projects' captures)."""

from __future__ import annotations

import pytest

from agent.ros2 import liveliness as lv
from agent.ros2.attachment import Attachment
from agent.ros2.keys import full_topic, topic_key
from agent.ros2.types import dds_name, type_hash, typestore

# printed by `ros2 topic info -v` under rmw_zenoh (Jazzy) and quoted in rmw_zenoh users' code
KNOWN = {
    "std_msgs/msg/String":
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "sensor_msgs/msg/Imu":
        "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/LaserScan":
        "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "sensor_msgs/msg/NavSatFix":
        "RIHS01_62223ab3fe210a15976021da7afddc9e200dc9ec75231c1b6a557fc598a65404",
    "nav_msgs/msg/OccupancyGrid":
        "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Odometry":
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs/msg/TFMessage":
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "geometry_msgs/msg/Twist":
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
}


@pytest.mark.parametrize("msgtype", sorted(KNOWN))
def test_type_hashes_match_rmw_zenoh(msgtype) -> None:
    assert type_hash(msgtype) == KNOWN[msgtype]


def test_every_published_type_hashes() -> None:
    for t in ("map_msgs/msg/OccupancyGridUpdate", "geometry_msgs/msg/PoseStamped",
              "visualization_msgs/msg/MarkerArray"):
        h = type_hash(t)
        assert h.startswith("RIHS01_") and len(h) == 7 + 64
    assert "map_msgs/msg/OccupancyGridUpdate" in typestore().types


def test_topic_keys_both_mappings() -> None:
    # rmw_zenoh's own example key (docs and its users): 0/chatter/std_msgs::msg::dds_::String_/...
    assert topic_key("rmw_zenoh", 0, "/chatter", "std_msgs/msg/String") == (
        "0/chatter/std_msgs::msg::dds_::String_/" + KNOWN["std_msgs/msg/String"])
    assert topic_key("rmw_zenoh", 7, "/r1/scan", "sensor_msgs/msg/LaserScan",
                     any_hash=True) == "7/r1/scan/sensor_msgs::msg::dds_::LaserScan_/*"
    assert topic_key("bridge", 0, "/r1/scan", "sensor_msgs/msg/LaserScan") == "r1/scan"
    assert dds_name("nav_msgs/msg/OccupancyGrid") == "nav_msgs::msg::dds_::OccupancyGrid_"
    assert full_topic("r1", "scan") == "/r1/scan" and full_topic("", "scan") == "/scan"
    assert full_topic("r1", "/tf_static") == "/tf_static"
    with pytest.raises(ValueError, match="bad ROS topic"):
        full_topic("", "a b")
    with pytest.raises(ValueError, match="domain"):
        topic_key("rmw_zenoh", 300, "/scan", "sensor_msgs/msg/LaserScan")


def test_liveliness_tokens_as_rmw_zenoh_writes_them() -> None:
    node = lv.Node(0, "22363ddafe5dc19901b95b42cce0393b", 0, "/", "_ros2cli_1106")
    # printed by `ros2 topic echo` under rmw_zenoh (Jazzy): a node in the root namespace
    assert node.token() == "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106"
    # a static_transform_publisher's /tf_static publisher (transient local, depth 1)
    st = lv.Node(0, "4fbe89d585c32f08f47d73e62323", 0, "/", "static_transform_publisher_x")
    assert st.endpoint(11, lv.PUBLISHER, "/tf_static", "tf2_msgs/msg/TFMessage",
                       lv.QOS_LATCHED) == (
        "@ros2_lv/0/4fbe89d585c32f08f47d73e62323/0/11/MP/%/%/static_transform_publisher_x/"
        "%tf_static/tf2_msgs::msg::dds_::TFMessage_/" + KNOWN["tf2_msgs/msg/TFMessage"]
        + "/:1:,1:,:,:,,")
    ns = lv.Node(3, "ab", 0, "/fleet", "magicmap")
    tok = lv.parse(ns.endpoint(2, lv.SUBSCRIPTION, "/r1/scan", "sensor_msgs/msg/LaserScan"))
    assert (tok.domain, tok.kind, tok.namespace, tok.node, tok.topic, tok.msgtype, tok.qos) == (
        3, "MS", "/fleet", "magicmap", "/r1/scan", "sensor_msgs/msg/LaserScan", "::,10:,:,:,,")
    with pytest.raises(ValueError, match="not an rmw_zenoh liveliness token"):
        lv.parse("magicmap/x/agents/a")


def test_attachment_layout() -> None:
    a = Attachment(5, 1_700_000_000_123_456_789, bytes(range(16)))
    raw = a.encode()
    # 33 bytes: int64 sequence, int64 ns timestamp, a length byte 16, the GID (rmw_zenoh's
    # zenoh-ext serialisation; PX4's rmw_attachment.h declares the same packed struct)
    assert len(raw) == 33 and raw[:8] == (5).to_bytes(8, "little") and raw[16] == 16
    assert Attachment.decode(raw) == a
    with pytest.raises(ValueError, match="33 bytes"):
        Attachment.decode(raw[:-1])
    with pytest.raises(ValueError, match="GID length"):
        Attachment.decode(raw[:16] + b"\x0f" + raw[17:])
