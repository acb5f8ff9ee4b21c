"""Overlay a robot's submaps at given poses into one occupied-cell raster (for evaluation).

This is not the map builder (that fuses R channels with a depth cost on the GPU); it answers one
question the front-end's tests and benchmark ask: do the submaps, placed at their *true* poses,
draw the walls where the ground-truth raster has them, and as sharply? Each occupied cell centre
is moved into the raster's frame and marked; nothing is blurred or thickened.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from agent.geometry import transform_points
from protocol.submap import OCCUPIED_THRESHOLD, Submap


def overlay_occupied(
    placed: Iterable[tuple[Submap, NDArray[np.float64]]],
    shape: tuple[int, int],
    origin: tuple[float, float] = (0.0, 0.0),
    resolution: float = 0.1,
    threshold: int = OCCUPIED_THRESHOLD,
) -> NDArray[np.bool_]:
    """Union of the occupied cells of each ``(submap, pose)`` on a raster of ``shape`` whose
    cell [0, 0] has its lower-left corner at ``origin`` (rows grow with y)."""
    out = np.zeros(shape, dtype=bool)
    for submap, pose in placed:
        pts = transform_points(np.asarray(pose, dtype=np.float64),
                               submap.occupied_points(threshold))
        col = np.floor((pts[:, 0] - origin[0]) / resolution).astype(np.int64)
        row = np.floor((pts[:, 1] - origin[1]) / resolution).astype(np.int64)
        ok = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
        out[row[ok], col[ok]] = True
    return out
