"""Local SLAM front-end: scan registration, EKF fusion, 10 cm submaps, odometry and GPS priors.

``LocalSlam(robot, LocalSlamOptions(), datum).add(reading) -> list[Event]``; see
``docs/frontend.md``.
"""

from agent.slam.events import Event, GpsPrior, OdometryConstraint, SubmapClosed, SubmapUpdated
from agent.slam.frontend import FrontendStats, LocalSlam
from agent.slam.options import (
    EkfOptions,
    GpsOptions,
    GridOptions,
    LocalSlamOptions,
    RegistrationOptions,
)

__all__ = [
    "EkfOptions",
    "Event",
    "FrontendStats",
    "GpsOptions",
    "GpsPrior",
    "GridOptions",
    "LocalSlam",
    "LocalSlamOptions",
    "OdometryConstraint",
    "RegistrationOptions",
    "SubmapClosed",
    "SubmapUpdated",
]
