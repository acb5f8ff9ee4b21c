"""What the front-end emits: grid revisions, closed submaps, and constraints for the pose graph.

Events are plain frozen dataclasses, so the runtime can persist, encode and publish them without
the front-end knowing about Zenoh, the store or the wire format.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.submap import Submap, SubmapId


@dataclass(frozen=True, slots=True)
class SubmapUpdated:
    """A new revision of a submap's grid (periodically while it is open, and once on close)."""

    submap: Submap


@dataclass(frozen=True, slots=True)
class SubmapClosed:
    """The final revision of a submap (``submap.closed`` is True); no more scans go into it."""

    submap: Submap


@dataclass(frozen=True, slots=True)
class OdometryConstraint:
    """Edge ``frm -> to``: the pose of submap ``to``'s origin in the frame of ``frm``
    (``relative(x_frm, x_to)``), with the EKF's covariance inverted into ``information``."""

    frm: SubmapId
    to: SubmapId
    z: NDArray[np.float64]
    information: NDArray[np.float64]
    stamp: float = 0.0


@dataclass(frozen=True, slots=True)
class GpsPrior:
    """Unary prior on a submap's origin in the fleet frame (UTM minus the fleet datum), from a
    GPS fix that passed the quality and innovation gates, with the compass for heading."""

    submap: SubmapId
    z: NDArray[np.float64]
    information: NDArray[np.float64]
    stamp: float = 0.0


Event = SubmapUpdated | SubmapClosed | OdometryConstraint | GpsPrior
