"""Sensor readings shared by every source (simulator, CARMEN logs, live drivers) and the front-end.

Each reading is a small frozen dataclass with a ``stamp`` in seconds on the source's clock.
Sources yield them in stamp order; the front-end consumes any iterable of them. Frames: the robot
base frame has x forward, y left; angles are counter-clockwise radians. Global quantities (GPS,
compass) are in an east-north frame: heading 0 points east, pi/2 north.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, slots=True)
class LaserScan:
    """One planar laser scan.

    ``ranges[k]`` is measured along ``angle_min + k * angle_increment`` in the sensor frame.
    A beam with a non-finite range, or a range >= ``range_max``, returned nothing: the space up to
    ``range_max`` along it is free but no obstacle was seen. ``sensor_pose`` is the scanner's pose
    in the robot base frame.
    """

    stamp: float
    ranges: NDArray[np.float32]
    angle_min: float
    angle_increment: float
    range_max: float
    range_min: float = 0.0
    sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def angles(self) -> NDArray[np.float64]:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))

    def valid_mask(self) -> NDArray[np.bool_]:
        r = self.ranges
        return np.isfinite(r) & (r > self.range_min) & (r < self.range_max)

    def points(self) -> NDArray[np.float64]:
        """Endpoints ``(N, 2)`` of the beams that hit something, in the robot base frame."""
        mask = self.valid_mask()
        a = self.angles[mask]
        r = self.ranges[mask].astype(np.float64)
        px, py = r * np.cos(a), r * np.sin(a)
        sx, sy, st = self.sensor_pose
        c, s = np.cos(st), np.sin(st)
        return np.stack([sx + c * px - s * py, sy + s * px + c * py], axis=-1)


@dataclass(frozen=True, slots=True)
class Odometry:
    """Cumulative wheel odometry: the robot's pose ``(x, y, theta)`` in its odometry frame."""

    stamp: float
    pose: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Imu:
    """Yaw rate (rad/s) and the body's roll and pitch (rad) from the inertial unit."""

    stamp: float
    yaw_rate: float
    roll: float
    pitch: float


@dataclass(frozen=True, slots=True)
class GpsFix:
    """A GPS fix in UTM metres with its quality indicators.

    ``fix`` is False when the receiver has no solution (indoors); easting/northing are then NaN.
    """

    stamp: float
    easting: float
    northing: float
    hdop: float
    satellites: int
    fix: bool = True


@dataclass(frozen=True, slots=True)
class Compass:
    """Magnetometer heading in the east-north frame (rad, 0 = east, counter-clockwise)."""

    stamp: float
    heading: float


@dataclass(frozen=True, slots=True)
class TerrainProfile:
    """A vertical profiler's terrain heights ahead of the robot.

    ``distances`` are metres ahead of the base along x, ``heights`` the terrain elevation there
    relative to the ground under the robot (m).
    """

    stamp: float
    distances: NDArray[np.float32]
    heights: NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class KnownMovers:
    """Positions of things known to move (other robots, from their broadcast poses), in the robot
    base frame at ``stamp``; laser hits within ``radius`` of them never become static obstacles."""

    stamp: float
    positions: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    radius: float = 0.5


SensorReading = LaserScan | Odometry | Imu | GpsFix | Compass | TerrainProfile | KnownMovers
