"""magicmap readings and maps to and from ROS 2 messages (rosbags message classes, no I/O).

Frames: a robot's odometry is ``<ns>odom -> <ns>base_link``, its laser mount the static
``base_link -> laser`` transform; the fleet map is frame ``map``. ROS stamps are integer
seconds and nanoseconds; magicmap's are float seconds (to 1 us near 1e9 s: relations files
match scans to 1 ms).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.io.beams import exact_angle
from agent.ros2.types import typestore
from agent.sensors import Compass, GpsFix, Imu, LaserScan, Odometry
from protocol.submap import UNKNOWN


def _t(name: str) -> Any:
    return typestore().types[name]


def to_time(stamp: float) -> Any:
    """Float seconds to ``builtin_interfaces/Time`` (rounded to the nanosecond)."""
    ns = to_ns(stamp)
    return _t("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def to_ns(stamp: float) -> int:
    """Float seconds to integer nanoseconds, rounded from the float's exact value (``stamp *
    1e9`` in floats would be up to 128 ns off at today's Unix stamps)."""
    return round(Fraction(stamp) * 1_000_000_000)


def from_time(t: Any) -> float:
    """``builtin_interfaces/Time`` to float seconds, correctly rounded (integer division), so
    a float stamp written by :func:`to_time` reads back as the same float."""
    return (int(t.sec) * 1_000_000_000 + int(t.nanosec)) / 1_000_000_000


def header(stamp: float, frame: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=to_time(stamp), frame_id=frame)


def quaternion(yaw: float, roll: float = 0.0, pitch: float = 0.0) -> Any:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return _t("geometry_msgs/msg/Quaternion")(
        x=sr * cp * cy - cr * sp * sy, y=cr * sp * cy + sr * cp * sy,
        z=cr * cp * sy - sr * sp * cy, w=cr * cp * cy + sr * sp * sy)


def euler(q: Any) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` of a quaternion (normalised first; zero quaternion raises)."""
    n = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not n > 1e-9 or not math.isfinite(n):
        raise ValueError(f"quaternion ({q.x}, {q.y}, {q.z}, {q.w}) has no rotation")
    x, y, z, w = q.x / n, q.y / n, q.z / n, q.w / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _pose(x: float, y: float, yaw: float) -> Any:
    return _t("geometry_msgs/msg/Pose")(
        position=_t("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
        orientation=quaternion(yaw))


def transform(stamp: float, parent: str, child: str, pose: tuple[float, float, float]) -> Any:
    """A ``geometry_msgs/TransformStamped`` of a planar pose."""
    x, y, yaw = pose
    return _t("geometry_msgs/msg/TransformStamped")(
        header=header(stamp, parent), child_frame_id=child,
        transform=_t("geometry_msgs/msg/Transform")(
            translation=_t("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=0.0),
            rotation=quaternion(yaw)))


def tf_message(transforms: list[Any]) -> Any:
    return _t("tf2_msgs/msg/TFMessage")(transforms=transforms)


def planar(tf: Any) -> tuple[float, float, float]:
    """The planar pose ``(x, y, yaw)`` of a ``TransformStamped``."""
    tr = tf.transform.translation
    return float(tr.x), float(tr.y), euler(tf.transform.rotation)[2]


# ------------------------------------------------------------------ sensors
def scan_msg(scan: LaserScan, frame: str = "laser") -> Any:
    n = len(scan.ranges)
    return _t("sensor_msgs/msg/LaserScan")(
        header=header(scan.stamp, frame), angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_min + scan.angle_increment * max(n - 1, 0)),
        angle_increment=float(scan.angle_increment), time_increment=0.0, scan_time=0.0,
        range_min=float(scan.range_min), range_max=float(scan.range_max),
        ranges=np.asarray(scan.ranges, dtype=np.float32),
        intensities=np.zeros(0, dtype=np.float32))


MAX_BEAMS = 100_000


def scan_reading(msg: Any, sensor_pose: tuple[float, float, float]) -> LaserScan:
    """A ``sensor_msgs/LaserScan`` as a reading, with the laser's mount on the base."""
    ranges = np.asarray(msg.ranges, dtype=np.float32)
    if len(ranges) > MAX_BEAMS:
        raise ValueError(f"LaserScan of {len(ranges)} beams (more than {MAX_BEAMS})")
    for name in ("angle_min", "angle_increment", "range_max", "range_min"):
        if not math.isfinite(getattr(msg, name)):
            raise ValueError(f"LaserScan {name} is not finite")
    if not msg.range_max > 0:
        raise ValueError(f"LaserScan range_max {msg.range_max} is not positive")
    return LaserScan(stamp=from_time(msg.header.stamp), ranges=ranges,
                     angle_min=exact_angle(msg.angle_min),
                     angle_increment=exact_angle(msg.angle_increment),
                     range_max=float(msg.range_max), range_min=float(msg.range_min),
                     sensor_pose=sensor_pose)


def odom_msg(odom: Odometry, frame: str = "odom", child: str = "base_link") -> Any:
    x, y, yaw = odom.pose
    cov = np.zeros(36, dtype=np.float64)
    return _t("nav_msgs/msg/Odometry")(
        header=header(odom.stamp, frame), child_frame_id=child,
        pose=_t("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(x, y, yaw), covariance=cov),
        twist=_t("geometry_msgs/msg/TwistWithCovariance")(
            twist=_t("geometry_msgs/msg/Twist")(
                linear=_t("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0),
                angular=_t("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)),
            covariance=cov.copy()))


YAW_DECIMALS = 9
"""Most digits after the point of a yaw :func:`exact_yaw` restores (text logs print 6)."""


def exact_yaw(value: float) -> float:
    """The shortest decimal (at most ``YAW_DECIMALS`` digits after the point) within a
    quaternion round trip's rounding of ``value`` (8 ulp; the trip is off by at most 2), else
    ``value`` itself.

    A yaw written as a quaternion and read back with :func:`euler` is off by a few ulp; where
    it was a short decimal (a CARMEN log's ``%.6f``), this restores the float the log parses
    to, so a log converted to a bag replays bit for bit as the log does. It never moves a yaw
    by more than 8 ulp (2e-15 rad)."""
    v = float(value)
    if not math.isfinite(v):
        return v
    tolerance = 8 * math.ulp(max(abs(v), 1.0))
    for digits in range(YAW_DECIMALS + 1):
        candidate = round(v, digits)
        if abs(candidate - v) <= tolerance:
            return candidate
    return v


def odom_reading(msg: Any) -> Odometry:
    """The planar pose of a ``nav_msgs/Odometry``; its yaw through :func:`exact_yaw`."""
    p = msg.pose.pose
    x, y = float(p.position.x), float(p.position.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError("Odometry position is not finite")
    yaw = exact_yaw(euler(p.orientation)[2])
    return Odometry(stamp=from_time(msg.header.stamp), pose=(x, y, yaw))


def imu_reading(msg: Any) -> Imu:
    """Yaw rate from ``angular_velocity.z``; roll and pitch from the orientation (zero when
    the orientation is unknown: covariance[0] == -1, as sensor_msgs/Imu says)."""
    rate = float(msg.angular_velocity.z)
    if not math.isfinite(rate):
        raise ValueError("Imu angular_velocity.z is not finite")
    roll = pitch = 0.0
    if float(msg.orientation_covariance[0]) != -1.0:
        roll, pitch, _ = euler(msg.orientation)
    return Imu(stamp=from_time(msg.header.stamp), yaw_rate=rate, roll=roll, pitch=pitch)


# ------------------------------------------------------------------ maps
def ros_occupancy(r: NDArray[np.uint8]) -> NDArray[np.int8]:
    """magicmap's R channel (0 free .. 255 occupied, 128 unknown) as OccupancyGrid values:
    -1 unknown, else ``round(R * 100 / 255)`` (0 free .. 100 occupied)."""
    out = ((r.astype(np.uint16) * 100 + 127) // 255).astype(np.int8)
    out[r == UNKNOWN] = -1
    return out


def occupancy_grid(r: NDArray[np.uint8], origin: tuple[float, float], resolution: float,
                   stamp: float, frame: str = "map") -> Any:
    """A ``nav_msgs/OccupancyGrid`` of R (rows growing with y, as OccupancyGrid's)."""
    h, w = r.shape
    info = _t("nav_msgs/msg/MapMetaData")(
        map_load_time=to_time(stamp), resolution=float(resolution), width=w, height=h,
        origin=_pose(origin[0], origin[1], 0.0))
    return _t("nav_msgs/msg/OccupancyGrid")(header=header(stamp, frame), info=info,
                                            data=ros_occupancy(r).reshape(-1))


def grid_update(r: NDArray[np.uint8], x: int, y: int, stamp: float, frame: str = "map") -> Any:
    """A ``map_msgs/OccupancyGridUpdate`` of the block whose lower-left cell is ``(x, y)``."""
    h, w = r.shape
    return _t("map_msgs/msg/OccupancyGridUpdate")(
        header=header(stamp, frame), x=int(x), y=int(y), width=w, height=h,
        data=ros_occupancy(r).reshape(-1))


def pose_stamped(stamp: float, frame: str, pose: tuple[float, float, float]) -> Any:
    return _t("geometry_msgs/msg/PoseStamped")(header=header(stamp, frame), pose=_pose(*pose))


_BASE_DEFAULTS = {"bool": False, "string": "", "float32": 0.0, "float64": 0.0}


def default_msg(msgtype: str, **fields: Any) -> Any:
    """A message of ``msgtype`` with every field not given at its zero value (rosbags' classes
    have no defaults; markers have a dozen fields nobody sets)."""
    _consts, defs = typestore().fielddefs[msgtype]
    values = {}
    for name, (kind, spec) in defs:
        if name in fields:
            values[name] = fields[name]
        elif kind.name == "BASE":
            values[name] = _BASE_DEFAULTS.get(spec[0], 0)
        elif kind.name == "NAME":
            values[name] = default_msg(spec)
        elif kind.name == "SEQUENCE":
            sub = spec[0]
            values[name] = (np.zeros(0, dtype=sub[1][0]) if sub[0].name == "BASE"
                            and sub[1][0] not in ("string", "bool") else [])
        else:  # fixed-size array
            sub, n = spec
            if sub[0].name == "BASE":
                values[name] = np.zeros(n, dtype=sub[1][0])
            else:
                values[name] = [default_msg(sub[1]) for _ in range(n)]
    return _t(msgtype)(**values)


_KIND_COLOURS = {"odometry": (0.3, 0.5, 1.0), "match": (0.1, 0.9, 0.2),
                 "operator": (1.0, 0.6, 0.0)}


def graph_markers(stamp: float, nodes: dict[Any, NDArray[np.float64]],
                  edges: list[tuple[str, Any, Any]], frame: str = "map") -> Any:
    """The constraint graph as a ``visualization_msgs/MarkerArray``: one ``SPHERE_LIST`` of
    submap origins and one ``LINE_LIST`` of constraints coloured by kind (odometry blue, match
    green, operator orange); each publication replaces the previous one (same ns and ids)."""
    point, colour = _t("geometry_msgs/msg/Point"), _t("std_msgs/msg/ColorRGBA")
    hdr = header(stamp, frame)
    ident = _pose(0.0, 0.0, 0.0)
    spheres = default_msg(
        "visualization_msgs/msg/Marker", header=hdr, ns="magicmap_submaps", id=0, type=7,
        action=0, pose=ident,
        scale=_t("geometry_msgs/msg/Vector3")(x=0.3, y=0.3, z=0.3),
        color=colour(r=1.0, g=1.0, b=1.0, a=1.0),
        points=[point(x=float(p[0]), y=float(p[1]), z=0.0) for p in nodes.values()])
    pts, cols = [], []
    for kind, a, b in edges:
        if a not in nodes or b not in nodes:
            continue
        r, g, bl = _KIND_COLOURS.get(kind, (0.7, 0.7, 0.7))
        for end in (a, b):
            pts.append(point(x=float(nodes[end][0]), y=float(nodes[end][1]), z=0.0))
            cols.append(colour(r=r, g=g, b=bl, a=1.0))
    lines = default_msg(
        "visualization_msgs/msg/Marker", header=hdr, ns="magicmap_constraints", id=1, type=5,
        action=0, pose=ident, scale=_t("geometry_msgs/msg/Vector3")(x=0.05, y=0.0, z=0.0),
        color=colour(r=1.0, g=1.0, b=1.0, a=1.0), points=pts, colors=cols)
    return _t("visualization_msgs/msg/MarkerArray")(markers=[spheres, lines])


def gps_reading(msg: Any, sigma_per_hdop: float, min_satellites: int,
                zone: int | None = None) -> GpsFix:
    """A ``sensor_msgs/NavSatFix`` as a fix in UTM metres for the front-end's GPS filter.

    NavSatFix carries neither HDOP nor a satellite count. The receiver's horizontal sigma
    (``sqrt((var_east + var_north) / 2)`` of ``position_covariance``) becomes the HDOP that
    the filter's own model (``sigma = hdop * sigma_per_hdop``) turns back into that sigma; a
    fix whose covariance is unknown gets an infinite HDOP (the filter rejects it on quality).
    A fix (status >= 0) counts as ``min_satellites``: its covariance is its quality."""
    from agent.ros2.utm import to_utm

    stamp = from_time(msg.header.stamp)
    if int(msg.status.status) < 0 or not (math.isfinite(msg.latitude)
                                          and math.isfinite(msg.longitude)):
        return GpsFix(stamp, math.nan, math.nan, math.inf, 0, fix=False)
    east, north, _ = to_utm(msg.latitude, msg.longitude, zone)
    cov = np.asarray(msg.position_covariance, dtype=np.float64)
    hdop = math.inf
    if int(msg.position_covariance_type) > 0 and np.isfinite(cov[[0, 4]]).all():
        hdop = math.sqrt(max(cov[0] + cov[4], 0.0) / 2) / sigma_per_hdop
    return GpsFix(stamp, float(east), float(north), hdop, min_satellites, fix=True)


def compass_reading(msg: Any) -> Compass | None:
    """The heading of an ``sensor_msgs/Imu`` whose orientation is absolute (REP-145: yaw 0 =
    east, counter-clockwise) and known (finite yaw variance), else None."""
    var = float(msg.orientation_covariance[8])
    if float(msg.orientation_covariance[0]) == -1.0 or not math.isfinite(var):
        return None
    return Compass(from_time(msg.header.stamp), euler(msg.orientation)[2])
