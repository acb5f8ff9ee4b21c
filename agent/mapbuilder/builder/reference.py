"""The NumPy reference of the builder's kernels: the same integers as the WGSL shaders.

Used by the tests to hold the shader to account and by agents with no GPU adapter. The fuse
takes the plain minimum over every entry of a tile's list (no early exit), so it also checks
that the shader's early exit on the entries' lower bounds loses nothing.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder import depth_cost
from agent.mapbuilder.builder.packing import BLOCK, BLOCK_CELLS, NONE, HostSink
from agent.mapbuilder.builder.tiles import FIXED_BITS, TILE, SubmapTable, TileLists
from agent.submap import OCCUPIED_THRESHOLD, UNKNOWN

_DI = np.tile(np.arange(TILE, dtype=np.int64), TILE)  # column within the tile, per cell
_DJ = np.repeat(np.arange(TILE, dtype=np.int64), TILE)  # row within the tile, per cell
_CHUNK_ENTRIES = 2048


def fuse(lists: TileLists, table: SubmapTable, store: HostSink, offsets: NDArray[np.int64],
         wc: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """R and B of each listed tile, ``(m, 32, 32)`` each (row = dj, column = di).

    ``store`` holds the submaps' blocks (see :mod:`.packing`); submap ``i``'s block table
    starts at pair ``offsets[i]``.
    """
    r_pool, b_pool, index = store.r, store.b, store.index.astype(np.int64)
    m = lists.tiles.size
    r_out = np.full((m, TILE * TILE), UNKNOWN, dtype=np.uint8)
    b_out = np.zeros((m, TILE * TILE), dtype=np.uint8)
    if m == 0 or lists.sub.size == 0:
        return r_out.reshape(m, TILE, TILE), b_out.reshape(m, TILE, TILE)
    # entries in listed-tile order, and the listed tile each belongs to
    n_entries = int(lists.count.sum())
    entry_tile = np.repeat(np.arange(m), lists.count)
    order = np.repeat(lists.start - (np.cumsum(lists.count) - lists.count), lists.count) \
        + np.arange(n_entries)
    none = np.iinfo(np.int64).max
    best = np.full((m, TILE * TILE), none, dtype=np.int64)
    best_cell = np.full((m, TILE * TILE), -1, dtype=np.int64)
    for c0 in range(0, n_entries, _CHUNK_ENTRIES):
        idx = order[c0:c0 + _CHUNK_ENTRIES]
        et = entry_tile[c0:c0 + _CHUNK_ENTRIES]
        sub = lists.sub[idx]
        a = table.affine[sub]
        u = (lists.bu[idx, None] + a[:, 0, None] * _DI + a[:, 1, None] * _DJ) >> FIXED_BITS
        v = (lists.bv[idx, None] + a[:, 2, None] * _DI + a[:, 3, None] * _DJ) >> FIXED_BITS
        w, h = table.width[sub, None], table.height[sub, None]
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        bw = (table.width[sub, None] + BLOCK - 1) // BLOCK
        slot = np.where(inside, offsets[sub, None] + (v // BLOCK) * bw + u // BLOCK, 0)
        blk = index[slot, 0]
        known = inside & (blk != NONE)
        inner = (v % BLOCK) * BLOCK + u % BLOCK
        r = np.where(known, r_pool[np.where(known, blk * BLOCK_CELLS + inner, 0)], UNKNOWN)
        cell = (slot << 8) | inner
        dc = u - table.origin_col[sub, None]
        dr = v - table.origin_row[sub, None]
        cost = depth_cost.cell_cost(r, (dc * dc + dr * dr) * table.dist_scale[sub, None],
                                    table.age[sub, None], wc)
        # lexicographic (cost, submap): the lower-numbered submap wins a tie
        key = np.where(cost == depth_cost.NO_CANDIDATE, none, (cost << 20) | sub[:, None])
        # entries of one tile are consecutive: reduce each run of them at once
        starts = np.concatenate([[0], np.flatnonzero(np.diff(et)) + 1])
        run_t = et[starts]
        kmin = np.minimum.reduceat(key, starts, axis=0)
        better = kmin < best[run_t]
        best[run_t] = np.where(better, kmin, best[run_t])
        run_of_row = np.repeat(np.arange(starts.size), np.diff(np.append(starts, et.size)))
        hit = (key == kmin[run_of_row]) & better[run_of_row]
        rr, cc = np.nonzero(hit)
        best_cell[run_t[run_of_row[rr]], cc] = cell[rr, cc]
    found = best_cell >= 0
    slot, inner = best_cell[found] >> 8, best_cell[found] & 0xFF
    r_out[found] = r_pool[index[slot, 0] * BLOCK_CELLS + inner]
    bblk = index[slot, 1]
    b_out[found] = np.where(bblk != NONE, b_pool[np.where(bblk != NONE, bblk, 0) * BLOCK_CELLS
                                                 + inner], 0)
    return r_out.reshape(m, TILE, TILE), b_out.reshape(m, TILE, TILE)


def binomial_weights(n: int) -> NDArray[np.int64]:
    """The 2n + 1 binomial weights, summing to 4**n (a Gaussian of variance n / 2 cells^2)."""
    w = np.array([1], dtype=np.int64)
    for _ in range(2 * n):
        w = np.convolve(w, [1, 1])
    return w


def blur_tiles(r_padded: NDArray[np.uint8], n: int, tiles_xy: NDArray[np.int64]
               ) -> NDArray[np.uint8]:
    """G of the listed tiles ``(m, 32, 32)``: the binomial blur of occupied cells.

    ``r_padded`` is the region's R with ``n`` extra cells (not occupied) on every side;
    ``tiles_xy`` ``(m, 2)`` the tile columns and rows. Each pass rounds to 0..255 exactly as
    the shader does: ``h = (sum_k w_k occ * 255 + 2**(2n-1)) >> 2n``, then
    ``g = (sum_k w_k h + 2**(2n-1)) >> 2n``.
    """
    m = tiles_xy.shape[0]
    if m == 0:
        return np.zeros((0, TILE, TILE), dtype=np.uint8)
    occ = (r_padded > OCCUPIED_THRESHOLD).astype(np.int64)
    if n == 0:
        out = np.empty((m, TILE, TILE), dtype=np.uint8)
        for i, (tx, ty) in enumerate(tiles_xy):
            out[i] = occ[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE] * 255
        return out
    w = binomial_weights(n)
    shift = 2 * n
    half = 1 << (shift - 1)
    span = TILE + 2 * n
    ys = tiles_xy[:, 1, None] * TILE + np.arange(span)  # padded rows of each tile's window
    xs = tiles_xy[:, 0, None] * TILE + np.arange(span)
    win = occ[ys[:, :, None], xs[:, None, :]]  # (m, span, span)
    hsum = sum(w[k] * win[:, :, k:k + TILE] for k in range(2 * n + 1))
    hrow = (hsum * 255 + half) >> shift  # (m, span, TILE)
    vsum = sum(w[k] * hrow[:, k:k + TILE, :] for k in range(2 * n + 1))
    return ((vsum + half) >> shift).astype(np.uint8)
