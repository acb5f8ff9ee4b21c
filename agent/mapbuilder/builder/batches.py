"""Which tiles a render fuses together, so that the grids each batch reads fit the resident
submap store (``BuilderOptions.resident_limit_mb``; docs/builder.md, "Windows and memory").

A render whose busy tiles read more grids than the store may hold is drawn in batches of
tiles, each uploading only the grids its tiles' lists name. Tiles are taken in Morton (Z)
order, so a batch is a compact patch of the map and a submap's tiles mostly fall in one
batch: each grid is uploaded about once per full render, not once per batch. A tile is never
split: one whose own lists need more than the bound makes a batch of its own (the store then
grows for it, up to ``store_limit_mb``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.packing import PackedSubmaps
from agent.mapbuilder.builder.tiles import TILE, Region, TileLists, entry_order
from protocol.submap import Submap

Fused = tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint16] | None]
"""R, B and (shader only, else None) each cell's winning submap, ``(m, 32, 32)`` each."""
Kernel = Callable[[TileLists, NDArray[np.int64]], Fused]
"""Fuses the listed tiles given every submap's offset in the store."""


def morton(x: NDArray[np.int64], y: NDArray[np.int64]) -> NDArray[np.int64]:
    """Interleaved bits of ``x`` and ``y`` (16 bits each): the Z-order key of a tile."""
    def spread(v: NDArray[np.int64]) -> NDArray[np.int64]:
        v = v & 0xFFFF
        v = (v | (v << 8)) & 0x00FF00FF
        v = (v | (v << 4)) & 0x0F0F0F0F
        v = (v | (v << 2)) & 0x33333333
        return (v | (v << 1)) & 0x55555555
    return spread(np.asarray(x, np.int64)) | (spread(np.asarray(y, np.int64)) << 1)


def entry_submaps(lists: TileLists) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The submap of every entry of the listed tiles in tile order, and the listed tile (its
    position in ``lists.tiles``) each belongs to."""
    order = entry_order(lists.start, lists.count)
    return lists.sub[order], np.repeat(np.arange(lists.tiles.size), lists.count)


def tile_batches(lists: TileLists, region: Region, cost: NDArray[np.int64], budget: int
                 ) -> list[NDArray[np.int64]]:
    """Positions in ``lists.tiles`` of each batch: every submap its tiles name costs
    ``cost[submap]`` once per batch, and a batch costs at most ``budget`` (unless one tile
    alone does). One batch of every tile when they all fit."""
    m = lists.tiles.size
    sub, tile = entry_submaps(lists)
    if m == 0 or int(cost[np.unique(sub)].sum()) <= budget:
        return [np.arange(m, dtype=np.int64)]
    tiles = lists.tiles
    perm = np.argsort(morton(tiles % region.tiles_x, tiles // region.tiles_x), kind="stable")
    pos = np.empty(m, dtype=np.int64)
    pos[perm] = np.arange(m)
    by = np.argsort(pos[tile], kind="stable")  # entries in Morton order of their tiles
    sub = sub[by]
    ends = np.cumsum(lists.count[perm])  # entries up to the end of each tile, Morton order
    out: list[NDArray[np.int64]] = []
    a = 0
    while a < m:
        e0 = int(ends[a - 1]) if a else 0
        rest = sub[e0:]
        # each submap costs once, at its first entry from here on
        _, first = np.unique(rest, return_index=True)
        c = np.zeros(rest.size, dtype=np.int64)
        c[first] = cost[rest[first]]
        through = np.cumsum(c)[ends[a:] - e0 - 1]  # cost of tiles a..a+k
        b = a + max(int(np.searchsorted(through, budget, side="right")), 1)
        out.append(perm[a:b])
        a = b
    return out


def fuse_in_batches(lists: TileLists, region: Region, store: PackedSubmaps, subs: list[Submap],
                    versions: list[tuple], cells: NDArray[np.int64], kernel: Kernel
                    ) -> tuple[Fused, int]:
    """What ``kernel`` makes of the listed tiles, and the number of batches: each batch's
    named grids made resident in ``store`` (``cells`` per submap, costed as the dense store
    holds them: ``PackedSubmaps.dense_bytes``), then ``kernel`` on its tiles."""
    cost = store.dense_bytes(subs, cells)
    parts = tile_batches(lists, region, cost, store.resident_bytes)

    def one(part: TileLists) -> Fused:
        named = np.zeros(len(subs), dtype=bool)
        named[entry_submaps(part)[0]] = True
        used = np.flatnonzero(named)
        offsets = np.zeros(len(subs), dtype=np.int64)  # unnamed submaps are never read
        offsets[used] = store.sync([subs[i] for i in used], [versions[i] for i in used])
        return kernel(part, offsets)

    if len(parts) == 1:
        return one(lists), 1
    m = lists.tiles.size
    r_t = np.empty((m, TILE, TILE), dtype=np.uint8)
    b_t = np.empty((m, TILE, TILE), dtype=np.uint8)
    w_t: NDArray[np.uint16] | None = None
    for idx in parts:
        r_t[idx], b_t[idx], w = one(lists.select(idx))
        if w is not None:
            if w_t is None:
                w_t = np.empty((m, TILE, TILE), dtype=np.uint16)
            w_t[idx] = w
    return (r_t, b_t, w_t), len(parts)
