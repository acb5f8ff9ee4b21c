"""Free-space consistency of two submaps under a proposed relative pose.

A wrong alignment puts one submap's walls where the other has seen through: its occupied cells
land on the other's *free* cells. A correct one puts them on walls (or on cells the other never
observed). Counting that contradiction over a few pairs checks a hypothesis against everything
the two maps saw, not only the correlation peak one match found: look-alike corridors score
well in correlation but cross doorways and rooms the other robot saw empty.

Pure NumPy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from agent.geometry import transform_points
from protocol.submap import FREE_THRESHOLD, OCCUPIED_THRESHOLD, Submap


@dataclass(frozen=True)
class Overlay:
    """Source occupied cells that land on the target's observed cells, by what they hit."""

    on_free: int
    """... on cells the target saw free (beyond ``tolerance_m`` of any of its walls)."""
    on_occupied: int
    """... within ``tolerance_m`` of one of the target's walls."""

    @property
    def observed(self) -> int:
        return self.on_free + self.on_occupied

    def __add__(self, other: Overlay) -> Overlay:
        return Overlay(self.on_free + other.on_free, self.on_occupied + other.on_occupied)

    @property
    def conflict(self) -> float:
        """Fraction of the observed landings that contradict the target (0 when none)."""
        return self.on_free / self.observed if self.observed else 0.0


def overlay(source: Submap, target: Submap, z: NDArray[np.float64],
            tolerance_m: float = 0.2) -> Overlay:
    """Where ``source``'s occupied cells land in ``target`` when ``z`` is the source's pose in the
    target's frame (``relative(x_target, x_source)``). A wall within ``tolerance_m`` counts as a
    hit, so centimetre misalignments and thick walls are not contradictions."""
    pts = source.occupied_points(OCCUPIED_THRESHOLD)
    if len(pts) == 0:
        return Overlay(0, 0)
    local = transform_points(np.asarray(z, dtype=np.float64), pts)
    res = target.resolution
    cols = np.floor((local[:, 0] - target.origin[0]) / res).astype(np.int64)
    rows = np.floor((local[:, 1] - target.origin[1]) / res).astype(np.int64)
    h, w = target.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    rows, cols = rows[inside], cols[inside]
    occ = target.occupancy > OCCUPIED_THRESHOLD
    reach = max(int(np.ceil(tolerance_m / res)), 0)
    near_wall = ndimage.binary_dilation(occ, iterations=reach) if reach and occ.any() else occ
    cell = target.occupancy[rows, cols]
    on_occupied = int(near_wall[rows, cols].sum())
    on_free = int(((cell < FREE_THRESHOLD) & ~near_wall[rows, cols]).sum())
    return Overlay(on_free=on_free, on_occupied=on_occupied)
