"""Which of an incremental render's tiles start from the last frame, and their lists.

The shader's walk from the frame (docs/builder.md, "Walking only what changed"): a redrawn tile
none of whose cells was won by a submap that changed since starts each cell from its winner and
walks only the changed submaps' entries; the winner's place in the tile's list is what the
shader needs to cost it again without its grid.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.tile_raster import tile_blocks
from agent.mapbuilder.builder.tiles import (
    NO_WINNER,
    TILE,
    FrameStart,
    Region,
    TileLists,
    entry_order,
)

LOOKUP_CELLS = 1 << 22
"""Bounds the table (tiles x submaps, 2 bytes each) that looks an incremental render's cells'
winners up in their tiles' lists: 8 MiB."""
NOT_LISTED = NO_WINNER - 1
"""Marks, while an incremental render looks its cells' winners up, one its tile no longer
lists (the tile then walks its whole list)."""


def start_from_frame(busy: TileLists, winners: NDArray[np.uint16],
                      ordinals: NDArray[np.uint16], changed: NDArray[np.bool_],
                      r_map: NDArray[np.uint8], b_map: NDArray[np.uint8], region: Region,
                      stats: dict) -> TileLists:
    """The lists to fuse of an incremental render's busy tiles: a tile none of whose cells was
    drawn from a submap that changed since (moved, new grid, gone) starts from the frame and
    walks only the entries of the changed submaps, and is left as drawn when it has none; the
    others walk their whole lists (docs/builder.md, "Walking only what changed").

    ``winners``: the frame's winner per cell by ordinal (``MapBuilder._ordinals``);
    ``ordinals``: this render's submaps' ordinals; ``changed`` per submap of this render;
    ``r_map``/``b_map`` the frame's rasters; ``stats`` gets the counts of tiles started from
    the frame and left as drawn."""
    m = busy.tiles.size
    n = ordinals.size
    if m == 0:
        return busy
    # each cell's winner in this render's numbering, n for none, n + 1 for changed or gone
    to_now = np.full(NO_WINNER + 1, n + 1, dtype=np.int32)
    to_now[NO_WINNER] = n
    kept = np.flatnonzero(~changed)
    to_now[ordinals[kept]] = kept
    now = to_now[winners[busy.tiles]]
    from_frame = (now.max(axis=1) <= n) & (busy.count < NOT_LISTED)
    ff = np.flatnonzero(from_frame)
    # every entry of the tiles in order, and the tile it belongs to
    pos = np.repeat(np.arange(m), busy.count)
    ent = entry_order(busy.start, busy.count)
    words = np.zeros((m, TILE * TILE), dtype=np.uint32)
    if ff.size:
        # where in its tile's list each cell's winner is: a table per tile over the submaps
        # its list names (compact numbers), a column for none and one for not listed
        row_of = np.full(m, -1, dtype=np.int64)
        row_of[ff] = np.arange(ff.size)
        mine = from_frame[pos]
        e_row, e_sub = row_of[pos[mine]], busy.sub[ent[mine]]
        named = np.unique(e_sub)
        col_of = np.full(n + 2, named.size + 1, dtype=np.int64)  # not listed
        col_of[n] = named.size  # none
        col_of[named] = np.arange(named.size)
        e_col, e_place = col_of[e_sub], ent[mine] - busy.start[pos[mine]]
        place = np.empty((ff.size, TILE * TILE), dtype=np.uint16)
        step = max(1, LOOKUP_CELLS // (named.size + 2))
        for r0 in range(0, ff.size, step):  # bounded tables, usually one
            r1 = min(r0 + step, ff.size)
            table = np.full((r1 - r0, named.size + 2), NOT_LISTED, dtype=np.uint16)
            table[:, named.size] = NO_WINNER
            sel = (e_row >= r0) & (e_row < r1)
            table[e_row[sel] - r0, e_col[sel]] = e_place[sel]
            place[r0:r1] = table[np.arange(r1 - r0)[:, None], col_of[now[ff[r0:r1]]]]
        lost = (place == NOT_LISTED).any(axis=1)
        if lost.any():  # a winner without an entry here: that tile walks its whole list
            from_frame[ff[lost]] = False
            ff, place = ff[~lost], place[~lost]
        r_t = tile_blocks(r_map, region, busy.tiles[ff])
        b_t = tile_blocks(b_map, region, busy.tiles[ff])
        words[ff] = (place.astype(np.uint32) << 16) | r_t.reshape(ff.size, -1) \
            | (b_t.reshape(ff.size, -1).astype(np.uint32) << 8)
    # the walk: every entry of a tile that starts afresh, the changed submaps' of the others
    walk = ~from_frame[pos] | changed[busy.sub[ent]]
    count = np.bincount(pos[walk], minlength=m).astype(np.int64)
    picked = ent[walk]
    lists = TileLists(tiles=busy.tiles, start=np.cumsum(count) - count, count=count,
                      sub=busy.sub[picked], lb=busy.lb[picked], bu=busy.bu[picked],
                      bv=busy.bv[picked],
                      start_from=FrameStart(from_frame=from_frame, words=words,
                                            w_start=busy.start,
                                            w_count=np.where(from_frame, busy.count, 0),
                                            w_sub=busy.sub, w_bu=busy.bu, w_bv=busy.bv))
    as_drawn = from_frame & (count == 0)
    stats["from_frame"] = int((from_frame & ~as_drawn).sum())
    stats["left_as_drawn"] = int(as_drawn.sum())
    return lists.select(~as_drawn)
