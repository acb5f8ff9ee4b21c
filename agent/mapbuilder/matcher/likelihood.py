"""The target's match likelihood: its occupied cells spread by a Gaussian, quantised to uint8.

We take the *maximum* of the Gaussians of nearby occupied cells (``exp(-d^2 / 2 sigma^2)`` of
the distance ``d`` to the nearest occupied cell) rather than their sum: a summed blur would make
a thick or doubly-seen wall score more than a thin one, and a matched point can only be "on" one
wall. Values are quantised to 0..255 so the GPU kernel can pack four cells in a word and both
the kernel and the NumPy reference sum exact integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from protocol.submap import Submap, is_occupied

LIKELIHOOD_MAX = 255


@dataclass(frozen=True)
class LikelihoodGrid:
    """A target's likelihood, with the geometry needed to look points up in it.

    ``values[row, col]`` covers target-local ``x in origin[0] + col*resolution + [0, res)`` and
    ``y in origin[1] + row*resolution + [0, res)``, exactly like the submap it came from.
    """

    values: NDArray[np.uint8]
    origin: tuple[float, float]
    resolution: float
    sigma_m: float


def occupied_mask(submap: Submap, threshold: int) -> NDArray[np.bool_]:
    return is_occupied(submap.occupancy, threshold)


def obstacle_distance(target: Submap, threshold: int) -> NDArray[np.float64] | None:
    """Distance in cells from every cell to the nearest occupied one (``None``: none occupied).

    Computed once per target and shared by the likelihoods of every sigma."""
    occ = occupied_mask(target, threshold)
    if not occ.any():
        return None
    return ndimage.distance_transform_edt(~occ)


def build_likelihood(target: Submap, sigma_m: float, threshold: int,
                     distance: NDArray[np.float64] | None = None) -> LikelihoodGrid:
    """The uint8 match likelihood of ``target`` for a Gaussian of ``sigma_m`` metres."""
    d = obstacle_distance(target, threshold) if distance is None else distance
    if d is None:
        values = np.zeros(target.shape, dtype=np.uint8)
    else:
        sigma_cells = sigma_m / target.resolution
        like = np.exp(-0.5 * (d / sigma_cells) ** 2)
        values = np.round(like * LIKELIHOOD_MAX).astype(np.uint8)
    return LikelihoodGrid(values=values, origin=(float(target.origin[0]), float(target.origin[1])),
                          resolution=float(target.resolution), sigma_m=float(sigma_m))


def source_points(source: Submap, threshold: int, max_points: int) -> NDArray[np.float64]:
    """Source-local centres ``(N, 2)`` of the occupied cells; evenly thinned above
    ``max_points`` so one huge submap cannot stall a matching cycle."""
    pts = source.occupied_points(threshold)
    if len(pts) > max_points:
        keep = np.linspace(0, len(pts) - 1, max_points).round().astype(np.int64)
        pts = pts[keep]
    return pts
