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
from agent.mapbuilder.builder.tiles import FIXED_BITS, TILE, SubmapTable, TileLists, entry_order
from protocol.submap import OCCUPIED_THRESHOLD, UNKNOWN

_DI = np.tile(np.arange(TILE, dtype=np.int64), TILE)  # column within the tile, per cell
_DJ = np.repeat(np.arange(TILE, dtype=np.int64), TILE)  # row within the tile, per cell
_CHUNK_ENTRIES = 2048


def _lookup(entry: NDArray[np.int64], di: NDArray[np.int64], dj: NDArray[np.int64],
            lists: TileLists, table: SubmapTable, r_pool: NDArray[np.uint8],
            index: NDArray[np.int64], offsets: NDArray[np.int64], wc: int
            ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Keys ``cost << 20 | submap`` (int64 max where unknown) and cell references
    ``slot << 8 | inner`` of entries ``entry`` at tile cells ``(di, dj)`` (broadcast)."""
    sub = lists.sub[entry]
    a = table.affine[sub]
    u = (lists.bu[entry] + a[..., 0] * di + a[..., 1] * dj) >> FIXED_BITS
    v = (lists.bv[entry] + a[..., 2] * di + a[..., 3] * dj) >> FIXED_BITS
    w, h = table.width[sub], table.height[sub]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    bw = (w + BLOCK - 1) // BLOCK
    slot = np.where(inside, offsets[sub] + (v // BLOCK) * bw + u // BLOCK, 0)
    blk = index[slot, 0]
    known = inside & (blk != NONE)
    inner = (v % BLOCK) * BLOCK + u % BLOCK
    r = np.where(known, r_pool[np.where(known, blk * BLOCK_CELLS + inner, 0)], UNKNOWN)
    dc = u - table.origin_col[sub]
    dr = v - table.origin_row[sub]
    cost = depth_cost.cell_cost(r, (dc * dc + dr * dr) * table.dist_scale[sub],
                                table.age[sub], wc)
    key = np.where(cost == depth_cost.NO_CANDIDATE, np.iinfo(np.int64).max, (cost << 20) | sub)
    return key, (slot << 8) | inner


def fuse(lists: TileLists, table: SubmapTable, store: HostSink, offsets: NDArray[np.int64],
         wc: int, exhaustive: bool = False) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """R and B of each listed tile, ``(m, 32, 32)`` each (row = dj, column = di).

    ``store`` holds the submaps' blocks (see :mod:`.packing`); submap ``i``'s block table
    starts at pair ``offsets[i]``. By default the lists are walked in rounds (the k-th entry
    of every tile at once) and a cell stops once the next entry's lower bound exceeds its best
    cost, like the shader; ``exhaustive`` takes the plain minimum over every entry instead
    (slow; the tests use it to show that the early stop loses nothing).
    """
    if lists.start_from is not None:
        raise ValueError("reference.fuse: lists that start from the last frame are the "
                         "shader's; the reference walks whole lists")
    r_pool, b_pool, index = store.r, store.b, store.index.astype(np.int64)
    if not exhaustive:
        return _fuse_rounds(lists, table, r_pool, b_pool, index, offsets, wc)
    m = lists.tiles.size
    r_out = np.full((m, TILE * TILE), UNKNOWN, dtype=np.uint8)
    b_out = np.zeros((m, TILE * TILE), dtype=np.uint8)
    if m == 0 or lists.sub.size == 0:
        return r_out.reshape(m, TILE, TILE), b_out.reshape(m, TILE, TILE)
    # entries in listed-tile order, and the listed tile each belongs to
    n_entries = int(lists.count.sum())
    entry_tile = np.repeat(np.arange(m), lists.count)
    order = entry_order(lists.start, lists.count)
    best = np.full((m, TILE * TILE), np.iinfo(np.int64).max, dtype=np.int64)
    best_cell = np.full((m, TILE * TILE), -1, dtype=np.int64)
    for c0 in range(0, n_entries, _CHUNK_ENTRIES):
        idx = order[c0:c0 + _CHUNK_ENTRIES]
        et = entry_tile[c0:c0 + _CHUNK_ENTRIES]
        # lexicographic (cost, submap): the lower-numbered submap wins a tie
        key, cell = _lookup(idx[:, None], _DI[None, :], _DJ[None, :], lists, table, r_pool,
                            index, offsets, wc)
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
    return _winners(best_cell, r_pool, b_pool, index, r_out, b_out)


def _fuse_rounds(lists: TileLists, table: SubmapTable, r_pool: NDArray[np.uint8],
                 b_pool: NDArray[np.uint8], index: NDArray[np.int64],
                 offsets: NDArray[np.int64], wc: int
                 ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    m = lists.tiles.size
    r_out = np.full((m, TILE * TILE), UNKNOWN, dtype=np.uint8)
    b_out = np.zeros((m, TILE * TILE), dtype=np.uint8)
    none = np.iinfo(np.int64).max
    best = np.full((m, TILE * TILE), none, dtype=np.int64)
    best_cell = np.full((m, TILE * TILE), -1, dtype=np.int64)
    live = np.flatnonzero(lists.count > 0)
    j = 0
    while live.size:
        entry = lists.start[live] + j
        lb = lists.lb[entry]
        # a cell needs entry j unless its best cost is already below the entry's bound
        need = (best[live] >> 20) >= lb[:, None]
        rows, cols = np.nonzero(need)
        if rows.size:
            key, cell = _lookup(entry[rows], _DI[cols], _DJ[cols], lists, table, r_pool, index,
                                offsets, wc)
            t = live[rows]
            better = key < best[t, cols]
            best[t[better], cols[better]] = key[better]
            best_cell[t[better], cols[better]] = cell[better]
        j += 1
        # a tile is done when its list ends or no cell needs its next (larger) bound
        live = live[(lists.count[live] > j) & need.any(axis=1)]
    return _winners(best_cell, r_pool, b_pool, index, r_out, b_out)


def _winners(best_cell: NDArray[np.int64], r_pool: NDArray[np.uint8], b_pool: NDArray[np.uint8],
             index: NDArray[np.int64], r_out: NDArray[np.uint8], b_out: NDArray[np.uint8]
             ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    m = best_cell.shape[0]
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


def _pairwise_sums(a: NDArray[np.unsignedinteger], passes: int, axis: int, top: int
                   ) -> NDArray[np.unsignedinteger]:
    """``passes`` rounds of ``a[k] + a[k + 1]`` along ``axis`` (each one element shorter),
    in the narrowest unsigned type that holds the sums (``top`` is the largest value of
    ``a``): the passes are memory-bound, so narrow sums are faster (docs/choices.md)."""
    for _ in range(passes):
        top *= 2
        if top > np.iinfo(a.dtype).max:
            a = a.astype(np.uint16 if top <= 0xFFFF else np.uint32 if top <= 0xFFFFFFFF
                         else np.uint64)
        a = a[:, :-1] + a[:, 1:] if axis == 1 else a[:-1] + a[1:]
    return a


def blur_window(r_padded: NDArray[np.uint8], n: int) -> NDArray[np.uint8]:
    """G of every cell of a window: ``r_padded`` is its R with ``n`` cells of context (or of
    unoccupied padding) on every side; the result is ``n`` cells smaller on every side.

    The same integers as :func:`blur_tiles` (and the shader), computed as 2n pairwise sums per
    axis over whole arrays (the binomial weights are the n-fold convolution of ``[1, 1]``):
    exact integer arithmetic, no per-tile windows. On a CPU adapter this is several times
    faster than the blur shader, so the builder uses it there.
    """
    occ = (r_padded > OCCUPIED_THRESHOLD).view(np.uint8)
    if n == 0:
        return occ * np.uint8(255)
    shift = 2 * n
    half = 1 << (shift - 1)
    s = _pairwise_sums(occ, shift, axis=1, top=1)
    h = ((s.astype(np.uint64 if shift > 24 else np.uint32) * 255 + half) >> shift)
    h = _pairwise_sums(h.astype(np.uint8), shift, axis=0, top=255)
    return ((h + half) >> shift).astype(np.uint8)
