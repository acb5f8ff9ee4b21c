"""Sensor models' options: rates and noise of every simulated sensor, all configurable.

Defaults follow the MAGIC 2010 UGVs (paper, section II): a SICK LMS111-like scanner (270 deg,
20 m, 10 Hz, 0.5 deg) mounted 50 cm up, a vertical terrain profiler, wheel odometry, an IMU, a
consumer GPS (about +-5 m, HDOP and satellite count) and a compass (about +-10 deg).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LaserOptions:
    rate: float = 10.0
    angle_min: float = -0.75 * np.pi
    increment: float = float(np.deg2rad(0.5))
    count: int = 541
    range_max: float = 20.0
    range_min: float = 0.05
    range_noise: float = 0.01        # 1-sigma (m)
    dropout: float = 0.01            # probability a beam returns nothing (reads range_max)
    mount: tuple[float, float, float] = (0.15, 0.0, 0.0)   # in the robot base frame
    mount_height: float = 0.5        # metres above the ground (documented; 2D world)


@dataclass(frozen=True)
class OdometryOptions:
    rate: float = 20.0
    trans_noise: float = 0.01        # 1-sigma fraction of the distance driven per step
    rot_noise: float = 0.005         # 1-sigma rad per metre driven
    turn_noise: float = 0.01         # 1-sigma fraction of the angle turned
    scale_bias_sigma: float = 0.01   # per-robot wheel-radius error (fraction, drawn once)
    slip_gain: float = 6.0           # noise multiplier at full vertical cost (rough ground, ramps)
    slip_loss: float = 0.08          # fraction of travel lost to slip at full vertical cost


@dataclass(frozen=True)
class ImuOptions:
    rate: float = 20.0
    yaw_rate_noise: float = 0.005    # rad/s 1-sigma
    yaw_rate_bias_sigma: float = 0.002
    tilt_noise: float = 0.005        # rad 1-sigma on roll and pitch


@dataclass(frozen=True)
class GpsOptions:
    rate: float = 2.0                # 1..10 Hz
    sigma: float = 2.0               # m per axis at HDOP 1 (so about +-5 m at 2-sigma, HDOP 1.2)
    correlation_time: float = 30.0   # s; GPS error wanders slowly, it is not white
    hdop_base: float = 0.9
    satellites_base: int = 11
    multipath_probability: float = 0.01
    multipath_near_building: float = 0.08   # extra probability next to buildings
    multipath_offset: tuple[float, float] = (8.0, 25.0)   # m, range of an outlier's jump
    near_building: float = 8.0       # m; closer than this the sky view degrades


@dataclass(frozen=True)
class CompassOptions:
    rate: float = 5.0
    noise: float = float(np.deg2rad(3.0))
    bias_sigma: float = float(np.deg2rad(4.0))   # per robot, drawn once


@dataclass(frozen=True)
class ProfilerOptions:
    rate: float = 5.0
    distances: tuple[float, ...] = tuple(np.round(np.linspace(0.3, 3.0, 28), 3).tolist())
    noise: float = 0.01


@dataclass(frozen=True)
class KnownMoversOptions:
    """Other robots' broadcast positions (what the fleet shares), for dynamic-object removal."""

    rate: float = 2.0
    noise: float = 0.05
    radius: float = 0.5
    range: float = 30.0


@dataclass(frozen=True)
class SensorOptions:
    laser: LaserOptions = field(default_factory=LaserOptions)
    odometry: OdometryOptions = field(default_factory=OdometryOptions)
    imu: ImuOptions = field(default_factory=ImuOptions)
    gps: GpsOptions = field(default_factory=GpsOptions)
    compass: CompassOptions = field(default_factory=CompassOptions)
    profiler: ProfilerOptions = field(default_factory=ProfilerOptions)
    known_movers: KnownMoversOptions = field(default_factory=KnownMoversOptions)
    robot_length: float = 0.6
    robot_width: float = 0.5

    @classmethod
    def noiseless(cls) -> SensorOptions:
        """Every noise source off: for tests that compare readings with geometry."""
        return cls(
            laser=LaserOptions(range_noise=0.0, dropout=0.0),
            odometry=OdometryOptions(trans_noise=0.0, rot_noise=0.0, turn_noise=0.0,
                                     scale_bias_sigma=0.0, slip_gain=0.0, slip_loss=0.0),
            imu=ImuOptions(yaw_rate_noise=0.0, yaw_rate_bias_sigma=0.0, tilt_noise=0.0),
            gps=GpsOptions(sigma=0.0, multipath_probability=0.0, multipath_near_building=0.0),
            compass=CompassOptions(noise=0.0, bias_sigma=0.0),
            profiler=ProfilerOptions(noise=0.0),
            known_movers=KnownMoversOptions(noise=0.0),
        )
