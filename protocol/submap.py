"""The in-memory submap: what the front-end produces, the wire carries (``SubmapGrid``), and
the matcher, builder and store share. It lives in ``protocol`` so the wire contract depends on
nothing of the agent.

A submap is a grid in its own local frame, whose origin is the robot's pose when the submap was
opened. Cell ``[row, col]`` covers local coordinates
``x in origin[0] + col * resolution + [0, resolution)`` and
``y in origin[1] + row * resolution + [0, resolution)``: rows grow with y (not image order; the
map writers flip for pictures).

Channels (uint8, see ``docs/DESIGN.md``):
- ``occupancy`` (R): occupancy probability times 255; ``UNKNOWN`` (128) where nothing was seen,
  below it free, above it occupied. The certainty of a cell is ``|R - 128| / 127``.
- ``vertical`` (B): vertical (terrain) cost, 0 flat to 255 impassable; 0 where unknown.
The navigation channel G is derived (Gaussian blur of occupied cells) where it is needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FREE = 0
UNKNOWN = 128
OCCUPIED = 255  # the value an occupied cell is written with
OCCUPIED_THRESHOLD = 160  # R above this counts as an obstacle (p > ~0.63): see is_occupied
FREE_THRESHOLD = 96  # R below this counts as free (p < ~0.38)


def is_occupied(occupancy: NDArray[np.uint8], threshold: int = OCCUPIED_THRESHOLD
                ) -> NDArray[np.bool_]:
    """The agent's obstacle rule: cells whose R exceeds ``threshold`` (strictly)."""
    return occupancy > threshold


class SubmapId(NamedTuple):
    """A submap is named by its robot and its sequence number on that robot."""

    robot: str
    seq: int

    def __str__(self) -> str:
        return f"{self.robot}/{self.seq}"


@dataclass(slots=True)
class Submap:
    """A submap's grid and the facts about it that every consumer needs."""

    id: SubmapId
    resolution: float
    origin: tuple[float, float]
    occupancy: NDArray[np.uint8]
    vertical: NDArray[np.uint8]
    stamp: float
    closed: bool = False
    revision: int = 0

    def __post_init__(self) -> None:
        if self.occupancy.dtype != np.uint8 or self.vertical.dtype != np.uint8:
            raise ValueError("submap channels must be uint8")
        if self.occupancy.shape != self.vertical.shape or self.occupancy.ndim != 2:
            raise ValueError(
                f"channel shapes differ or are not 2-D: {self.occupancy.shape} vs "
                f"{self.vertical.shape}"
            )
        if not (self.resolution > 0 and np.isfinite(self.resolution)):
            raise ValueError(f"resolution must be positive, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape  # type: ignore[return-value]

    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the grid in the submap's local frame."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, y0, x0 + w * self.resolution, y0 + h * self.resolution

    def occupied_points(self, threshold: int = OCCUPIED_THRESHOLD) -> NDArray[np.float64]:
        """Local-frame centres ``(N, 2)`` of the cells whose R exceeds ``threshold``."""
        rows, cols = np.nonzero(is_occupied(self.occupancy, threshold))
        x = self.origin[0] + (cols + 0.5) * self.resolution
        y = self.origin[1] + (rows + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)
