"""The ROS 2 type store (rosbags, no ROS install) and the RIHS01 type hashes rmw_zenoh keys on.

Types come from rosbags' built-in Jazzy store; ``map_msgs/msg/OccupancyGridUpdate`` is not in
it and is registered here from its message definition (ros-planning/navigation_msgs). The
definitions, and so the hashes, are the same in Humble, Jazzy and Kilted for every type used.
"""

from __future__ import annotations

from functools import lru_cache

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

OCCUPANCY_GRID_UPDATE = """\
std_msgs/Header header
int32 x
int32 y
uint32 width
uint32 height
int8[] data
"""

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
GRID_UPDATE = "map_msgs/msg/OccupancyGridUpdate"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """rosbags' Jazzy type store with map_msgs' OccupancyGridUpdate added (built once)."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(OCCUPANCY_GRID_UPDATE, GRID_UPDATE))
    return ts


@lru_cache(maxsize=64)
def type_hash(msgtype: str) -> str:
    """``RIHS01_<64 hex>``: the ROS 2 type-description hash of ``msgtype`` (``pkg/msg/Name``)."""
    return typestore().hash_rihs01(msgtype)


def dds_name(msgtype: str) -> str:
    """The DDS-mangled name rmw_zenoh puts in keys and tokens: ``pkg::msg::dds_::Name_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"
