"""Which part of the world a render covers: the whole map, an asked-for window, or a sliding
window when the whole map would not fit the memory limit."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.options import BuilderOptions
from agent.mapbuilder.builder.tiles import TILE, Region, SubmapFacts
from protocol.submap import Submap

BYTES_PER_CELL = 26
"""What one output cell costs during a render: the frame's R, G, B and the returned copy
(6), the frame's winner per cell (2), the fuse readback (R, B and winner: 4) and the winners
renumbered from it (2), the blur raster, readback and copy (10), and the padded R (1),
rounded up."""


RECENT_S = 120.0
"""Submaps stamped this long before the newest count as the fleet's recent activity."""
WINDOW_SLACK_CHUNKS = 1
"""How far (chunks, per axis) the activity centre may stray before the window follows."""


def max_cells(options: BuilderOptions) -> int:
    return int(options.memory_limit_mb * 2**20 // BYTES_PER_CELL)


def world_bounds(submaps: list[Submap], poses: NDArray[np.float64],
                 facts: SubmapFacts | None = None) -> tuple[float, float, float, float] | None:
    """Fleet-frame bounding box of every submap's grid at its pose (None when empty);
    ``facts``: the submaps' :class:`SubmapFacts`, read instead of the submaps when given."""
    if not submaps:
        return None
    if facts is not None:  # local x0 y0 x1 y1
        ext = np.stack([facts.ox, facts.oy, facts.ox + facts.w * facts.res,
                        facts.oy + facts.h * facts.res], axis=-1)
    else:
        ext = np.array([sm.extent() for sm in submaps], dtype=np.float64)
    lx = ext[:, [0, 2, 2, 0]]
    ly = ext[:, [1, 1, 3, 3]]
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    gx = poses[:, 0:1] + c * lx - s * ly
    gy = poses[:, 1:2] + s * lx + c * ly
    return float(gx.min()), float(gy.min()), float(gx.max()), float(gy.max())


def activity_centre(stamps: NDArray[np.float64], poses: NDArray[np.float64]
                    ) -> NDArray[np.float64]:
    """Mean position of the submaps stamped within ``RECENT_S`` of the newest: where the fleet
    has been mapping lately (one robot: just behind it; a fleet: a point that drifts slowly,
    not one that jumps to whichever robot closed the last submap)."""
    recent = stamps >= stamps.max() - RECENT_S
    return poses[recent, :2].mean(axis=0)


def choose_region(submaps: list[Submap], poses: NDArray[np.float64],
                  window: tuple[float, float, float, float] | None,
                  options: BuilderOptions, limit: int | None = None,
                  previous: Region | None = None, follow_newest: bool = False,
                  facts: SubmapFacts | None = None) -> tuple[Region, bool]:
    """The region to render and whether it is a window of a larger area; ``limit``: at most
    this many cells (default what ``memory_limit_mb`` allows), for an automatic region.

    A sliding window is centred on :func:`activity_centre` in whole chunks; ``previous`` (the
    last render's region) is kept while it has the same size and the centre is within
    ``WINDOW_SLACK_CHUNKS`` chunks of where it would put the window, so that consecutive renders
    share their region and cached tiles. ``follow_newest``: centre on the newest submap
    instead (the smallest window, when the fleet's middle reaches more submaps than the store
    holds: an edge where a robot is mapping reaches fewer)."""
    res = options.resolution
    limit = max_cells(options) if limit is None or window is not None else limit
    if window is not None:
        region = Region.covering(tuple(float(v) for v in window), res, 1)
        cells = region.width * region.height
        if cells > limit:
            raise ValueError(f"MapBuilder.render: window {window} needs {cells} cells "
                             f"({cells * BYTES_PER_CELL / 2**20:.0f} MiB), over "
                             f"memory_limit_mb={options.memory_limit_mb}")
        return region, True
    bounds = world_bounds(submaps, poses, facts)
    if bounds is None:
        return Region(origin=(0.0, 0.0), resolution=res, tiles_x=1, tiles_y=1), False
    region = Region.covering(bounds, res, options.chunk_tiles)
    if region.width * region.height <= limit:
        return region, False
    # sliding window: the largest rectangle that fits, centred on the fleet's recent
    # activity, moving in whole chunks and only beyond a slack, so that consecutive frames
    # share their region (and cached tiles)
    chunk = TILE * options.chunk_tiles
    side_cells = int(math.isqrt(limit))
    w = min(region.width, max(chunk, side_cells // chunk * chunk))
    h = min(region.height, max(chunk, (limit // w) // chunk * chunk))
    stamps = facts.stamps if facts is not None else \
        np.array([sm.stamp for sm in submaps], dtype=np.float64)
    centre = poses[int(np.argmax(stamps)), :2] if follow_newest \
        else activity_centre(stamps, poses)
    step = chunk * res
    cx = round((centre[0] - w * res / 2 - region.origin[0]) / step)
    cy = round((centre[1] - h * res / 2 - region.origin[1]) / step)
    if previous is not None and (previous.width, previous.height) == (w, h):
        px = round((previous.origin[0] - region.origin[0]) / step)
        py = round((previous.origin[1] - region.origin[1]) / step)
        if abs(px - cx) <= WINDOW_SLACK_CHUNKS and abs(py - cy) <= WINDOW_SLACK_CHUNKS:
            cx, cy = px, py
    cx = min(max(cx, 0), (region.width - w) // chunk)
    cy = min(max(cy, 0), (region.height - h) // chunk)
    origin = (region.origin[0] + cx * step, region.origin[1] + cy * step)
    return Region(origin=origin, resolution=res, tiles_x=w // TILE, tiles_y=h // TILE), True


def store_fits(submaps: list[Submap], reach: NDArray[np.bool_], options: BuilderOptions
               ) -> bool:
    """Whether the grids of the submaps that reach a region fit the submap store
    (``store_limit_mb``) with the store's growth margin, at 2 bytes a cell (the shader's
    texture; the NumPy pools of seen blocks take no more)."""
    cells = sum(sm.shape[0] * sm.shape[1] for sm, r in zip(submaps, reach.tolist(),
                                                             strict=True) if r)
    return 2 * cells * 1.25 <= options.store_limit_mb * 2**20
