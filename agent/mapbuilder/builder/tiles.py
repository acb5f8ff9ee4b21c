"""Where submaps land in the global map: the output region, its tiles, and per-tile submap lists.

Both the shader and the NumPy reference work in *gather* form: for each output tile (32 x 32
cells) a list of the submaps whose footprint overlaps it, each entry carrying the fixed-point
affine map from the tile's cells to that submap's cells. All floating point happens here, once
per (tile, submap) pair; everything per cell is integer, so both back ends agree exactly.

Fixed point: a submap cell coordinate ``u`` (column, continuous) of output cell
``(tx * 32 + di, ty * 32 + dj)`` is ``(bu + a11 * di + a12 * dj) >> 16``; the same for ``v``
(row). ``>> 16`` of a signed integer is a floor in WGSL and in NumPy alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder import depth_cost
from agent.mapbuilder.builder.options import BuilderOptions
from agent.mapbuilder.builder.packing import KNOWN_SHIFT
from protocol.submap import Submap

TILE = 32
FIXED_BITS = 16
FIXED_ONE = 1 << FIXED_BITS
MAX_SUBMAP_SIDE = 4096


@dataclass(frozen=True, slots=True)
class Region:
    """A rectangle of whole tiles of the global map, in the fleet frame.

    Cell ``[row, col]`` covers ``x in origin[0] + col * resolution + [0, resolution)`` and the
    same for y with ``row`` (rows grow with y, as in :class:`~protocol.submap.Submap`).
    """

    origin: tuple[float, float]
    resolution: float
    tiles_x: int
    tiles_y: int

    @property
    def width(self) -> int:
        return self.tiles_x * TILE

    @property
    def height(self) -> int:
        return self.tiles_y * TILE

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    @property
    def n_tiles(self) -> int:
        return self.tiles_x * self.tiles_y

    def bounds(self) -> tuple[float, float, float, float]:
        x0, y0 = self.origin
        return x0, y0, x0 + self.width * self.resolution, y0 + self.height * self.resolution

    @staticmethod
    def covering(bounds: tuple[float, float, float, float], resolution: float,
                 snap_tiles: int = 1) -> Region:
        """The smallest region on the global tile lattice (multiples of ``snap_tiles`` tiles
        from the fleet frame's origin) that contains ``bounds``."""
        xmin, ymin, xmax, ymax = bounds
        if not all(np.isfinite(v) for v in bounds) or xmax <= xmin or ymax <= ymin:
            raise ValueError(f"map bounds must be finite and non-empty, got {bounds}")
        step = TILE * snap_tiles * resolution
        ix0, iy0 = np.floor(xmin / step), np.floor(ymin / step)
        ix1, iy1 = np.ceil(xmax / step), np.ceil(ymax / step)
        ix1, iy1 = max(ix1, ix0 + 1), max(iy1, iy0 + 1)
        return Region(origin=(float(ix0 * step), float(iy0 * step)), resolution=resolution,
                      tiles_x=int(ix1 - ix0) * snap_tiles, tiles_y=int(iy1 - iy0) * snap_tiles)


@dataclass(slots=True)
class SubmapTable:
    """The per-submap facts the kernels need, as arrays indexed by submap number (sorted ids).

    ``affine`` is ``(n, 4)`` int64: a11, a12, a21, a22 in 1/65536 submap cells per output cell;
    ``u0``/``v0`` (float64) the submap cell coordinate of output cell (0, 0)'s centre.
    """

    affine: NDArray[np.int64]
    affine_f: NDArray[np.float64]
    u0: NDArray[np.float64]
    v0: NDArray[np.float64]
    width: NDArray[np.int64]
    height: NDArray[np.int64]
    origin_col: NDArray[np.int64]
    origin_row: NDArray[np.int64]
    dist_scale: NDArray[np.int64]
    age: NDArray[np.int64]
    floor: NDArray[np.int64] | None = None
    """Per-submap cost every one of its cells pays at least (its least uncertainty times the
    certainty weight), added to the entries' lower bounds; None counts as 0."""

    def __len__(self) -> int:
        return int(self.width.size)

    def subset(self, keep: NDArray[np.int64]) -> SubmapTable:
        """The table of submaps ``keep`` (renumbered 0, 1, ...), age terms unchanged."""
        return SubmapTable(**{f: (None if getattr(self, f) is None else getattr(self, f)[keep])
                              for f in self.__dataclass_fields__})


def check_submap(sm: Submap, where: str) -> None:
    """Reject a submap the integer cost cannot represent, naming it and why."""
    h, w = sm.shape
    if h == 0 or w == 0:
        raise ValueError(f"{where}: submap {sm.id} has an empty grid {sm.shape}")
    if h > MAX_SUBMAP_SIDE or w > MAX_SUBMAP_SIDE:
        raise ValueError(f"{where}: submap {sm.id} grid {sm.shape} exceeds "
                         f"{MAX_SUBMAP_SIDE} cells per side")
    if not all(np.isfinite(v) for v in sm.origin):
        raise ValueError(f"{where}: submap {sm.id} origin {sm.origin} is not finite")
    if not np.isfinite(sm.stamp):
        raise ValueError(f"{where}: submap {sm.id} stamp {sm.stamp} is not finite")


@dataclass(frozen=True, slots=True)
class SubmapFacts:
    """What :func:`submap_table` needs of each submap apart from its pose, as arrays: read
    once per set of submaps (a Python pass over thousands of them costs milliseconds, and an
    incremental render moves poses, not grids)."""

    submaps: list[Submap]
    res: NDArray[np.float64]
    ox: NDArray[np.float64]
    oy: NDArray[np.float64]
    h: NDArray[np.int64]
    w: NDArray[np.int64]
    stamps: NDArray[np.float64]

    @staticmethod
    def of(submaps: list[Submap]) -> SubmapFacts:
        shapes = np.array([s.shape for s in submaps], dtype=np.int64).reshape(-1, 2)
        origins = np.array([s.origin for s in submaps], dtype=np.float64).reshape(-1, 2)
        return SubmapFacts(submaps=list(submaps),
                           res=np.array([s.resolution for s in submaps], dtype=np.float64),
                           ox=origins[:, 0], oy=origins[:, 1], h=shapes[:, 0], w=shapes[:, 1],
                           stamps=np.array([s.stamp for s in submaps], dtype=np.float64))

    def table(self, poses: NDArray[np.float64], region: Region, options: BuilderOptions
              ) -> SubmapTable:
        """Affine maps from ``region``'s cells into each submap's cells, and the cost terms."""
        n = len(self.submaps)
        res, ox, oy, h, w = self.res, self.ox, self.oy, self.h, self.w
        x, y, th = (poses[:, 0], poses[:, 1], poses[:, 2]) if n else (res, res, res)
        c, s = np.cos(th), np.sin(th)
        ro = region.resolution
        k = ro / res
        # centre of output cell (0, 0) relative to the submap's pose
        dx = region.origin[0] + 0.5 * ro - x
        dy = region.origin[1] + 0.5 * ro - y
        u0 = (c * dx + s * dy - ox) / res
        v0 = (-s * dx + c * dy - oy) / res
        affine_f = np.stack([c * k, s * k, -s * k, c * k], axis=-1).reshape(n, 4)
        affine = np.round(affine_f * FIXED_ONE).astype(np.int64)
        ocol = np.floor(-ox / res).astype(np.int64)
        orow = np.floor(-oy / res).astype(np.int64)
        kscale = depth_cost.distance_scale(res, options)
        far = np.maximum(np.abs(ocol), np.abs(w - 1 - ocol)) ** 2 + \
            np.maximum(np.abs(orow), np.abs(h - 1 - orow)) ** 2
        too_far = far * kscale >= depth_cost.DIST_COST_MAX
        if np.any(too_far):
            bad = self.submaps[int(np.argmax(too_far))]
            raise ValueError(f"MapBuilder: submap {bad.id} reaches too far from its origin "
                             f"({bad.shape} cells, origin {bad.origin}) for the depth cost")
        return SubmapTable(affine=affine, affine_f=affine_f, u0=u0, v0=v0, width=w, height=h,
                           origin_col=ocol, origin_row=orow, dist_scale=kscale,
                           age=depth_cost.age_costs(self.stamps, options))


def submap_table(submaps: list[Submap], poses: NDArray[np.float64], region: Region,
                 options: BuilderOptions) -> SubmapTable:
    """Affine maps from ``region``'s cells into each submap's cells, and the cost terms."""
    return SubmapFacts.of(submaps).table(poses, region, options)


def footprint_tiles(table: SubmapTable, region: Region) -> NDArray[np.int64]:
    """``(n, 4)`` inclusive tile ranges ``tx0, ty0, tx1, ty1`` of each submap's bounding box
    in ``region`` (clipped; empty where ``tx1 < tx0``)."""
    n = len(table)
    if n == 0:
        return np.zeros((0, 4), dtype=np.int64)
    # submap grid corners in submap cells -> output cells (inverse of the affine)
    cu = np.stack([np.zeros(n), table.width, table.width, np.zeros(n)], axis=-1)
    cv = np.stack([np.zeros(n), np.zeros(n), table.height, table.height], axis=-1)
    a = table.affine_f
    det = a[:, 0] * a[:, 3] - a[:, 1] * a[:, 2]
    du, dv = cu - table.u0[:, None], cv - table.v0[:, None]
    # continuous output-cell indices of the corners; a cell reaches the grid only if its
    # centre index lies between them, so one cell of margin covers every rounding
    gx = (a[:, 3, None] * du - a[:, 1, None] * dv) / det[:, None]
    gy = (-a[:, 2, None] * du + a[:, 0, None] * dv) / det[:, None]
    tx0 = np.floor((gx.min(axis=1) - 1.0) / TILE)
    ty0 = np.floor((gy.min(axis=1) - 1.0) / TILE)
    tx1 = np.floor((gx.max(axis=1) + 1.0) / TILE)
    ty1 = np.floor((gy.max(axis=1) + 1.0) / TILE)
    out = np.stack([np.maximum(tx0, 0), np.maximum(ty0, 0),
                    np.minimum(tx1, region.tiles_x - 1), np.minimum(ty1, region.tiles_y - 1)],
                   axis=-1)
    return out.astype(np.int64)


def entry_order(start: NDArray[np.int64], count: NDArray[np.int64]) -> NDArray[np.int64]:
    """Positions in CSR entry arrays of every entry of the listed rows (``start``/``count``
    per row), row after row."""
    return np.repeat(start - (np.cumsum(count) - count), count) + np.arange(int(count.sum()))


NO_WINNER = 0xFFFF
"""The winner recorded for a cell no submap knows (and the most submaps one render numbers)."""


@dataclass(slots=True)
class FrameStart:
    """Where listed tiles start from the last frame instead of from nothing (the shader's
    incremental walk: docs/builder.md, "Walking only what changed"), per listed tile.

    ``from_frame``: ``(m,)`` whether the tile starts from the frame (its list then holds only
    the entries of submaps that changed). ``words``: ``(m, 1024)`` per cell (row * 32 +
    column) the R | B << 8 the frame drew, and in the high half the position of the cell's
    winner in the tile's winners' list (``NO_WINNER``: none). The winners' lists, in CSR form
    like :class:`TileLists`' entries: ``w_start``/``w_count`` per tile into the shared
    ``w_sub``/``w_bu``/``w_bv`` (the winners' entries of the tile, unchanged since drawn)."""

    from_frame: NDArray[np.bool_]
    words: NDArray[np.uint32]
    w_start: NDArray[np.int64]
    w_count: NDArray[np.int64]
    w_sub: NDArray[np.int64]
    w_bu: NDArray[np.int64]
    w_bv: NDArray[np.int64]

    def select(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> FrameStart:
        return FrameStart(from_frame=self.from_frame[keep], words=self.words[keep],
                          w_start=self.w_start[keep], w_count=self.w_count[keep],
                          w_sub=self.w_sub, w_bu=self.w_bu, w_bv=self.w_bv)


@dataclass(slots=True)
class TileLists:
    """Per-tile submap lists for the tiles to render, in CSR form.

    ``tiles``: ``(m,)`` tile numbers (``ty * tiles_x + tx``) to render, ascending.
    ``start``/``count``: each tile's slice of the entry arrays.
    Entries (sorted by tile, then lower bound, then submap): ``sub`` submap number, ``lb`` a
    lower bound of the cost of any of the submap's cells in the tile (the shader stops once it
    exceeds the best cost found), ``bu``/``bv`` fixed-point submap coordinates of the tile's
    first cell. ``start_from``: where tiles start from the last frame (shader only), else
    None.
    """

    tiles: NDArray[np.int64]
    start: NDArray[np.int64]
    count: NDArray[np.int64]
    sub: NDArray[np.int64]
    lb: NDArray[np.int64]
    bu: NDArray[np.int64]
    bv: NDArray[np.int64]
    start_from: FrameStart | None = None

    def select(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> TileLists:
        """The lists of the tiles marked in (or indexed by) ``keep`` (entries are shared,
        not copied)."""
        return TileLists(tiles=self.tiles[keep], start=self.start[keep],
                         count=self.count[keep], sub=self.sub, lb=self.lb, bu=self.bu,
                         bv=self.bv, start_from=None if self.start_from is None
                         else self.start_from.select(keep))


def tile_lists(table: SubmapTable, region: Region, dirty: NDArray[np.bool_] | None = None,
               subset: NDArray[np.int64] | None = None,
               known: tuple[NDArray[np.int32], NDArray[np.int64], NDArray[np.int64]] | None = None
               ) -> TileLists:
    """Entries for every (tile, submap) pair whose footprints overlap, over the tiles marked in
    ``dirty`` (``(n_tiles,)`` bool; all tiles when None). ``subset`` restricts the submaps.

    ``known`` (see :func:`.packing.known_block_tables`) drops the pairs whose reachable cells
    all lie in unseen blocks: they could only be skipped cell by cell, so dropping them changes
    no result and saves the shader a walk through them."""
    ranges = footprint_tiles(table, region)
    subs = np.arange(len(table)) if subset is None else np.asarray(subset, dtype=np.int64)
    ranges = ranges[subs]
    nx = np.maximum(ranges[:, 2] - ranges[:, 0] + 1, 0)
    ny = np.maximum(ranges[:, 3] - ranges[:, 1] + 1, 0)
    counts = nx * ny
    total = int(counts.sum())
    sub = np.repeat(subs, counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(total, dtype=np.int64) - first
    rep_nx = np.repeat(nx, counts)
    tx = np.repeat(ranges[:, 0], counts) + local % np.maximum(rep_nx, 1)
    ty = np.repeat(ranges[:, 1], counts) + local // np.maximum(rep_nx, 1)
    tile = ty * region.tiles_x + tx
    if dirty is not None:
        keep = dirty[tile]
        sub, tx, ty, tile = sub[keep], tx[keep], ty[keep], tile[keep]

    a = table.affine_f[sub]
    gx0 = (tx * TILE).astype(np.float64)
    gy0 = (ty * TILE).astype(np.float64)
    bu = np.round((table.u0[sub] + a[:, 0] * gx0 + a[:, 1] * gy0) * FIXED_ONE).astype(np.int64)
    bv = np.round((table.v0[sub] + a[:, 2] * gx0 + a[:, 3] * gy0) * FIXED_ONE).astype(np.int64)
    # the exact integer range of cells the tile reaches in the submap: the corners of the
    # tile, whose extremes are the start plus the negative (positive) steps (the floor shift
    # is monotone, so the extreme of the shifted corners is the shifted extreme)
    steps = table.affine * (TILE - 1)
    lo, hi = np.minimum(steps, 0), np.maximum(steps, 0)
    umin = (bu + (lo[:, 0] + lo[:, 1])[sub]) >> FIXED_BITS
    umax = (bu + (hi[:, 0] + hi[:, 1])[sub]) >> FIXED_BITS
    vmin = (bv + (lo[:, 2] + lo[:, 3])[sub]) >> FIXED_BITS
    vmax = (bv + (hi[:, 2] + hi[:, 3])[sub]) >> FIXED_BITS
    w, h = table.width[sub], table.height[sub]
    hit = (umax >= 0) & (umin < w) & (vmax >= 0) & (vmin < h)
    sub, tile, bu, bv = sub[hit], tile[hit], bu[hit], bv[hit]
    umin, umax = np.maximum(umin[hit], 0), np.minimum(umax[hit], w[hit] - 1)
    vmin, vmax = np.maximum(vmin[hit], 0), np.minimum(vmax[hit], h[hit] - 1)
    if known is not None:
        flat, base, pitch = known
        b, pt = base[sub], pitch[sub]
        ks = KNOWN_SHIFT
        c0, c1 = umin >> ks, (umax >> ks) + 1
        row0, row1 = b + (vmin >> ks) * pt, b + ((vmax >> ks) + 1) * pt
        seen = flat[row1 + c1] - flat[row0 + c1] - flat[row1 + c0] + flat[row0 + c0]
        k = seen > 0
        sub, tile, bu, bv = sub[k], tile[k], bu[k], bv[k]
        umin, umax, vmin, vmax = umin[k], umax[k], vmin[k], vmax[k]
    oc, orow = table.origin_col[sub], table.origin_row[sub]
    dc = np.maximum(0, np.maximum(umin - oc, oc - umax))
    dr = np.maximum(0, np.maximum(vmin - orow, orow - vmax))
    lb = (dc * dc + dr * dr) * table.dist_scale[sub] + table.age[sub]
    if table.floor is not None:
        lb = lb + table.floor[sub]

    order = np.argsort((tile << 31) | np.minimum(lb, (1 << 31) - 1), kind="stable")
    sub, tile, bu, bv, lb = sub[order], tile[order], bu[order], bv[order], lb[order]
    if dirty is None:
        tiles = np.arange(region.n_tiles, dtype=np.int64)
    else:
        tiles = np.flatnonzero(dirty).astype(np.int64)
    start = np.searchsorted(tile, tiles, side="left")
    end = np.searchsorted(tile, tiles, side="right")
    return TileLists(tiles=tiles, start=start.astype(np.int64),
                     count=(end - start).astype(np.int64),
                     sub=sub, lb=lb, bu=bu, bv=bv)
