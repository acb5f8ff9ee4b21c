"""The integer depth cost that decides which submap a global cell is taken from.

The paper renders every submap as a quad whose fragment depth is an "inverted bowl": low at the
submap's origin (where its robot stood, so its data is densest and best registered), rising
with the squared distance from it, raised further for uncertain cells and for old submaps. The
depth test then keeps, for every output cell, the cheapest submap, whatever the drawing order.

Here the cost is an unsigned integer in units of 1/16 output cell^2, computed identically by the
WGSL shader and the NumPy reference (no floating point is involved past the per-submap setup,
so the two agree bit for bit)::

    cost = d2 * k_s                        squared distance from the submap's origin cell,
                                           in submap cells^2, scaled to output cells^2 (k_s)
         + (127 - min(|R - 128|, 127)) * Wc   uncertainty of the cell
         + age_s                           per-submap age term

Cells with ``R == UNKNOWN`` take no part at all: unknown never hides known. Ties go to the
submap that sorts first by :class:`~protocol.submap.SubmapId`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.options import BuilderOptions

COST_UNITS_PER_CELL2 = 16
"""Cost units per squared output cell: fine enough that distance, certainty and age mix."""
AGE_COST_MAX = 1 << 30
"""The age term is clamped here so that the sum stays below 2**31 (about 2 years at the
default weight)."""
DIST_COST_MAX = 1 << 30
"""``d2 * k_s`` of the far corner of any submap must stay below this (checked on input)."""
NO_CANDIDATE = 0xFFFFFFFF
"""The cost of a cell no submap knows."""


def certainty_weight(options: BuilderOptions) -> int:
    """Cost units per grey level of uncertainty (``Wc``)."""
    per_cell2 = options.certainty_weight_m2 / (options.resolution ** 2)
    return int(round(per_cell2 * COST_UNITS_PER_CELL2 / 127.0))


def distance_scale(submap_resolution: NDArray[np.float64], options: BuilderOptions
                   ) -> NDArray[np.int64]:
    """``k_s``: cost units per squared submap cell, so distance is measured in metres."""
    ratio = submap_resolution / options.resolution
    return np.maximum(1, np.round(COST_UNITS_PER_CELL2 * ratio * ratio)).astype(np.int64)


def age_costs(stamps: NDArray[np.float64], options: BuilderOptions) -> NDArray[np.int64]:
    """Per-submap age term: the newest submap pays 0, older ones pay for their age.

    Each term is ``round(stamp * k)`` taken from the newest one's, so adding a newer submap
    shifts every cost by the same amount and changes no winner: tiles the new submap does not
    touch need no redraw.
    """
    if stamps.size == 0:
        return np.zeros(0, dtype=np.int64)
    per_s = options.age_weight_m2_per_s / (options.resolution ** 2) * COST_UNITS_PER_CELL2
    q = np.round(stamps * per_s).astype(np.int64)
    return np.clip(q.max() - q, 0, AGE_COST_MAX)


def cell_cost(r: NDArray[np.integer], d2k: NDArray[np.integer], age: NDArray[np.integer],
              wc: int) -> NDArray[np.int64]:
    """The cost of cells with occupancy ``r`` (uint8), scaled squared distance ``d2k`` and age
    term ``age``; ``NO_CANDIDATE`` where ``r`` is UNKNOWN."""
    r = r.astype(np.int64)
    uncertainty = 127 - np.minimum(np.abs(r - 128), 127)
    cost = d2k.astype(np.int64) + uncertainty * wc + age.astype(np.int64)
    return np.where(r == 128, NO_CANDIDATE, cost)
