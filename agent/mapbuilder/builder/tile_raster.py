"""The region's rasters as tiles: write, read and mark 32 x 32-cell blocks of them."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.tiles import TILE, Region
from protocol.submap import OCCUPIED_THRESHOLD


def put_tiles(dst: NDArray[np.uint8], region: Region, tiles: NDArray[np.int64],
              data: NDArray[np.uint8] | np.uint8) -> None:
    """Write ``(m, 32, 32)`` tile blocks (or one value) into the region raster."""
    if tiles.size == 0:
        return
    if tiles.size == region.n_tiles and np.ndim(data) == 3:
        dst[...] = data.reshape(region.tiles_y, region.tiles_x, TILE, TILE) \
            .transpose(0, 2, 1, 3).reshape(region.shape)
        return
    view = dst.reshape(region.tiles_y, TILE, region.tiles_x, TILE)
    view[tiles // region.tiles_x, :, tiles % region.tiles_x, :] = data


def tile_blocks(raster: NDArray[np.uint8], region: Region, tiles: NDArray[np.int64]
                ) -> NDArray[np.uint8]:
    """``(m, 32, 32)`` copies of ``tiles``' blocks of the region raster."""
    view = raster.reshape(region.tiles_y, TILE, region.tiles_x, TILE)
    return view[tiles // region.tiles_x, :, tiles % region.tiles_x, :]


def occupied(r_map: NDArray[np.uint8], region: Region, tiles: NDArray[np.int64]
             ) -> NDArray[np.bool_]:
    """``(m, 32, 32)`` occupied cells of ``tiles``."""
    return tile_blocks(r_map, region, tiles) > OCCUPIED_THRESHOLD


def dilate(mask: NDArray[np.bool_], region: Region) -> NDArray[np.bool_]:
    """Tiles within one tile of a marked tile (the blur reaches less than a tile)."""
    m = mask.reshape(region.tiles_y, region.tiles_x)
    p = np.pad(m, 1)
    out = np.zeros_like(m)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            out |= p[dy:dy + m.shape[0], dx:dx + m.shape[1]]
    return out.reshape(-1)
