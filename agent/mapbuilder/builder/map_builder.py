"""MapBuilder: fuses every submap at its optimised pose into the global map, incrementally.

One call of :meth:`MapBuilder.render` is one frame of the paper's builder. The builder keeps the
last frame as tiles: the next call redraws only the tiles touched by submaps that appeared,
disappeared, changed grid (revision) or moved beyond ``move_threshold_m`` /
``turn_threshold_rad`` (their old footprint and their new one), so a loop closure that shifts a
few submaps costs a few tiles. A submap that moved less keeps the pose it was drawn at, so the
frame always equals a full render at those "drawn" poses.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder import depth_cost, reference
from agent.mapbuilder.builder.batches import Fused, fuse_in_batches
from agent.mapbuilder.builder.frame_start import start_from_frame
from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.options import BuilderOptions
from agent.mapbuilder.builder.packing import (
    HostSink,
    PackedSubmaps,
    known_block_tables,
    min_uncertainties,
    submap_version,
)
from agent.mapbuilder.builder.tile_raster import dilate, occupied, put_tiles
from agent.mapbuilder.builder.tiles import (
    NO_WINNER,
    TILE,
    Region,
    SubmapFacts,
    SubmapTable,
    TileLists,
    check_submap,
    footprint_tiles,
    tile_lists,
)
from agent.mapbuilder.builder.window import choose_region, store_fits
from protocol.submap import Submap, SubmapId

log = logging.getLogger(__name__)

BLUR_BAND_TILES = 8
"""Tile rows the host blur handles at once (256 cells): bounds its temporaries to a few MiB
per band whatever the map's size, at no measurable cost in time."""
BLUR_GAP_TILES = 2
"""Columns of tiles not to blur that split a band's blurred tiles into separate boxes: a
box's context costs 2n cells a side, so a gap of a tile or two is cheaper to blur through."""


@dataclass(slots=True)
class _Frame:
    """The cached last render."""

    region: Region
    r: NDArray[np.uint8]
    g: NDArray[np.uint8]
    b: NDArray[np.uint8]
    ids: list[SubmapId]
    # what each submap (frame numbering) looked like when its tiles were drawn
    drawn_at: dict[SubmapId, int]
    drawn_poses: NDArray[np.float64]
    drawn_versions: list[tuple]
    # every (submap, tile) entry of the frame, unsorted; lbd = lower bound without age
    e_sub: NDArray[np.int64]
    e_tile: NDArray[np.int64]
    e_lbd: NDArray[np.int64]
    e_bu: NDArray[np.int64]
    e_bv: NDArray[np.int64]
    winners: NDArray[np.uint16] | None = None
    """``(n_tiles, 1024)`` per cell (row * 32 + column) the ordinal (``MapBuilder._ordinals``)
    of the submap it was drawn from, ``NO_WINNER`` for none; None without the shader."""


@dataclass(slots=True)
class RenderStats:
    """What the last render did (for logs and benchmarks)."""

    tiles_total: int = 0
    tiles_fused: int = 0
    tiles_blurred: int = 0
    entries: int = 0
    submaps_in_region: int = 0
    backend: str = "numpy"
    gpu_bytes: int = 0
    extra: dict = field(default_factory=dict)


class MapBuilder:
    """Renders the global map from submaps and their optimised poses (pure computation)."""

    def __init__(self, options: BuilderOptions | None = None, use_gpu: bool | None = None,
                 datum: tuple[float, float] | None = None) -> None:
        self.options = options or BuilderOptions()
        self.datum = datum
        want_gpu = self.options.use_gpu if use_gpu is None else use_gpu
        store_limit = int(self.options.store_limit_mb * 2**20)
        self._kernels = None
        if want_gpu:
            from agent.gpu import get_context

            ctx = get_context()
            if ctx is not None:
                from agent.mapbuilder.builder.gpu import GpuKernels

                self._kernels = GpuKernels(ctx)
        sink = self._kernels.sink if self._kernels is not None else HostSink()
        self._store = PackedSubmaps(sink, store_limit,
                                    int(self.options.resident_limit_mb * 2**20))
        self._frame: _Frame | None = None
        self._region: Region | None = None
        """The region of the frame :meth:`invalidate` dropped (where a window stays)."""
        self._checked: dict[SubmapId, tuple] = {}
        self._facts: tuple[list[tuple], SubmapFacts] | None = None
        """The per-submap arrays of the last render's submaps, with their versions."""
        self._ordinals: dict[SubmapId, int] = {}
        """A number per submap that stays the same from render to render (the frame's
        winners are recorded by it), renumbered at each full render."""
        self._wc = depth_cost.certainty_weight(self.options)
        if 127 * self._wc >= 2**30:
            raise ValueError("BuilderOptions.certainty_weight_m2="
                             f"{self.options.certainty_weight_m2} is too large for the integer "
                             "depth cost")
        self.stats = RenderStats()

    @property
    def backend(self) -> str:
        """``"wgpu"`` when the shader runs, ``"numpy"`` for the reference."""
        return "wgpu" if self._kernels is not None else "numpy"

    def invalidate(self) -> None:
        """Forget the cached frame: the next render draws every tile (of the same region: a
        sliding window stays where it was)."""
        if self._frame is not None:
            self._region = self._frame.region
        self._frame = None

    # ------------------------------------------------------------------ render
    def render(self, submaps: dict[SubmapId, Submap], poses: dict[SubmapId, NDArray[np.float64]],
               window: tuple[float, float, float, float] | None = None) -> GlobalMap:
        """The global map of ``submaps`` at ``poses`` (fleet frame), or of ``window``.

        Submaps without a pose are left out (not yet in the graph). ``window`` is
        ``(xmin, ymin, xmax, ymax)`` in metres; it must fit ``memory_limit_mb``. Without one the
        map covers every submap, or, when that would exceed the limit, a sliding window of the
        largest size that fits, centred on the fleet's recent activity and kept from one render
        to the next while that stays within a chunk (``window.choose_region``;
        ``GlobalMap.windowed``).
        """
        opts = self.options
        ids = sorted(k for k in submaps if k in poses)
        subs = [submaps[k] for k in ids]
        versions = [submap_version(sm) for sm in subs]
        for k, sm, ver in zip(ids, subs, versions, strict=True):
            if self._checked.get(k) == ver:
                continue
            if sm.id != k:
                raise ValueError(f"MapBuilder.render: submaps[{k}] holds submap {sm.id}")
            check_submap(sm, "MapBuilder.render")
            self._checked[k] = ver
        pose_arr = _pose_array(ids, poses)
        if not np.all(np.isfinite(pose_arr)):
            bad = ids[int(np.argmax(~np.isfinite(pose_arr).all(axis=1)))]
            raise ValueError(f"MapBuilder.render: pose of {bad} is not finite: {poses[bad]}")
        drawn = _as_drawn(self._frame, ids, versions) if self._frame is not None else None
        pose_arr = self._drawn_poses(drawn, pose_arr)

        if self._facts is None or self._facts[0] != versions:
            self._facts = (versions, SubmapFacts.of(subs))
        facts = self._facts[1]
        previous = self._frame.region if self._frame is not None else self._region
        region, windowed = choose_region(subs, pose_arr, window, opts, previous=previous,
                                         facts=facts)
        # only the submaps whose footprint reaches the region take part (and are uploaded)
        newest = False
        while True:
            full_table = self._facts[1].table(pose_arr, region, opts)
            rng = footprint_tiles(full_table, region)
            reach = (rng[:, 2] >= rng[:, 0]) & (rng[:, 3] >= rng[:, 1])
            cells = region.width * region.height
            if window is not None or store_fits(subs, reach, opts):
                break
            smallest = cells <= 64 * TILE * TILE
            if smallest and newest:
                break
            # the grids this region needs would overflow the submap store: a smaller window,
            # placed as for the memory limit; at the smallest size, one centred on the
            # newest submap instead (the fleet's middle reaches the most submaps)
            newest = smallest
            region, windowed = choose_region(subs, pose_arr, None, opts,
                                             cells if smallest else int(cells * 0.7),
                                             previous=previous, follow_newest=newest,
                                             facts=facts)
        cells = self._facts[1].h * self._facts[1].w
        if reach.all():
            table = full_table
        else:
            inside = np.flatnonzero(reach)
            ids = [ids[i] for i in inside]
            subs = [subs[i] for i in inside]
            versions = [versions[i] for i in inside]
            pose_arr = pose_arr[inside]
            cells = cells[inside]
            if drawn is not None:
                drawn = (drawn[0][inside], drawn[1][inside])
            table = full_table.subset(inside)
            # ages count from the newest submap taking part, as for any render of these
            table.age = depth_cost.age_costs(self._facts[1].stamps[inside], opts)
        if window is not None and 2 * int(cells.sum()) > self._store.limit_bytes:
            raise ValueError(f"MapBuilder: the {len(subs)} submaps this render needs take "
                             f"{2 * int(cells.sum()) / 2**20:.1f} MiB of grids, over the "
                             f"{self._store.limit_bytes / 2**20:.1f} MiB of store_limit_mb; "
                             "render a smaller window")
        self._store.note(subs, versions)
        known, floors = self._store.derived(subs, _block_facts)
        table.floor = floors * self._wc

        frame = self._frame
        stats = RenderStats(tiles_total=region.n_tiles, submaps_in_region=len(subs),
                            backend=self.backend)
        if frame is not None and frame.winners is not None and \
                len(self._ordinals) + len(ids) >= NO_WINNER:
            frame = None  # the ordinals would overflow: a full render numbers them afresh
        if frame is not None and frame.region == region:
            dirty, changed, keep = self._dirty_tiles(frame, ids, drawn, pose_arr, region)
            if ids == frame.ids:
                remap = np.arange(len(ids), dtype=np.int64)
            else:
                old_to_new = {k: i for i, k in enumerate(ids)}
                remap = np.array([old_to_new.get(k, -1) for k in frame.ids], dtype=np.int64)
            keep_mask = keep[frame.e_sub] if frame.e_sub.size else np.zeros(0, bool)
            e = [a[keep_mask] for a in (frame.e_sub, frame.e_tile, frame.e_lbd, frame.e_bu,
                                        frame.e_bv)]
            e[0] = remap[e[0]]
            new = self._entries(table, region, np.flatnonzero(changed), known)
            dirty[new[1]] = True  # new footprints
            e = [np.concatenate([a, b]) for a, b in zip(e, new, strict=True)]
            r_map, g_map, b_map = _writable(frame)
            winners = frame.winners
            ordinals = None
            if winners is not None:
                for i in np.flatnonzero(changed).tolist():
                    self._ordinals.setdefault(ids[i], len(self._ordinals))
                ordinals = np.array([self._ordinals[k] for k in ids], dtype=np.uint16)
        else:
            dirty = np.ones(region.n_tiles, dtype=bool)
            full_lists = tile_lists(table, region, None, None, known)
            e = list(self._entries_of(full_lists, table))
            r_map = np.full(region.shape, 128, dtype=np.uint8)
            g_map = np.zeros(region.shape, dtype=np.uint8)
            b_map = np.zeros(region.shape, dtype=np.uint8)
            winners = ordinals = None
            if self._kernels is not None and len(ids) < NO_WINNER:
                self._ordinals = {k: i for i, k in enumerate(ids)}
                ordinals = np.arange(len(ids), dtype=np.uint16)
                winners = np.full((region.n_tiles, TILE * TILE), NO_WINNER, dtype=np.uint16)

        if dirty.any():
            incremental = frame is not None and frame.region == region
            # a full render's lists are already in the order _lists would sort them into
            lists = self._lists(e, table, region, dirty) if incremental else full_lists
            # G depends only on which cells are occupied: redrawn tiles whose occupied
            # cells stay the same need no blur (nor do their neighbours)
            occ_before = occupied(r_map, region, lists.tiles) if incremental else None
            stats.entries = int(lists.sub.size)
            # tiles no submap reaches are unknown without asking a kernel
            empty = lists.count == 0
            put_tiles(r_map, region, lists.tiles[empty], np.uint8(128))
            put_tiles(b_map, region, lists.tiles[empty], np.uint8(0))
            busy = lists.select(~empty)
            if winners is not None:
                winners[lists.tiles[empty]] = NO_WINNER
                if incremental:
                    busy = start_from_frame(busy, winners, ordinals, changed, r_map, b_map,
                                            region, stats.extra)
            stats.tiles_fused = int(busy.tiles.size)
            if busy.tiles.size:
                r_t, b_t, w_t = self._fuse(busy, table, region, subs, versions, cells, stats)
                put_tiles(r_map, region, busy.tiles, r_t)
                put_tiles(b_map, region, busy.tiles, b_t)
                if winners is not None and not incremental:  # numbered as the ordinals
                    winners[busy.tiles] = w_t.reshape(-1, TILE * TILE)
                elif winners is not None:
                    lut = np.full(NO_WINNER + 1, NO_WINNER, dtype=np.uint16)
                    lut[:ordinals.size] = ordinals
                    winners[busy.tiles] = lut[w_t].reshape(-1, TILE * TILE)
            if occ_before is not None:
                same = (occ_before == occupied(r_map, region, lists.tiles)).all(axis=(1, 2))
                dirty = np.zeros_like(dirty)
                dirty[lists.tiles[~same]] = True
            self._blur(region, r_map, g_map, dirty, stats)
        self._frame = _Frame(region=region, r=r_map, g=g_map, b=b_map, ids=ids,
                             drawn_at={k: i for i, k in enumerate(ids)},
                             drawn_poses=pose_arr.copy(), drawn_versions=versions,
                             e_sub=e[0], e_tile=e[1], e_lbd=e[2], e_bu=e[3], e_bv=e[4],
                             winners=winners)
        self.stats = stats
        for raster in (r_map, g_map, b_map):  # handed out as they are: read-only
            raster.setflags(write=False)
        return GlobalMap(r=r_map, g=g_map, b=b_map, origin=region.origin,
                         resolution=region.resolution, datum=self.datum, windowed=windowed,
                         submaps=len(subs))

    # ------------------------------------------------------------------ helpers
    def _fuse(self, lists: TileLists, table: SubmapTable, region: Region, subs: list[Submap],
              versions: list[tuple], cells: NDArray[np.int64], stats: RenderStats) -> Fused:
        """R, B and (shader only) winners of the listed tiles, in batches that fit the
        resident store."""
        def kernel(part: TileLists, offsets: NDArray[np.int64]) -> Fused:
            if self._kernels is not None:
                out = self._kernels.fuse(part, table, offsets, self._wc)
                stats.gpu_bytes = max(stats.gpu_bytes, self._kernels.gpu_bytes)
                return out
            r_t, b_t = reference.fuse(part, table, self._store.sink, offsets, self._wc)
            return r_t, b_t, None

        fused, stats.extra["batches"] = fuse_in_batches(
            lists, region, self._store, subs, versions, cells, kernel)
        return fused

    def _blur(self, region: Region, r_map: NDArray[np.uint8], g_map: NDArray[np.uint8],
              dirty: NDArray[np.bool_], stats: RenderStats) -> None:
        """Recompute G on the tiles within one tile of a redrawn one; tiles with no occupied
        cell within one tile are 0 without asking a kernel. Only those tiles and their
        neighbours are read, so an incremental render touches no more."""
        n = self.options.blur_taps_half
        near = dilate(dirty, region)
        # which tiles hold an occupied cell, read only where it matters (near or next to it)
        ask = np.flatnonzero(dilate(near, region))
        has_occ = np.zeros(region.n_tiles, dtype=bool)
        if ask.size:
            has_occ[ask] = occupied(r_map, region, ask).any(axis=(1, 2))
        has_occ = dilate(has_occ, region)
        bt = np.flatnonzero(near & has_occ)
        put_tiles(g_map, region, np.flatnonzero(near & ~has_occ), np.uint8(0))
        stats.tiles_blurred = int(bt.size)
        if bt.size == 0:
            return
        kernels = self._kernels
        if kernels is not None and not kernels.ctx.is_cpu:
            r_pad = np.pad(r_map, n, constant_values=0) if n else r_map
            txy = np.stack([bt % region.tiles_x, bt // region.tiles_x], axis=-1)
            g_t = kernels.blur(r_pad, n, txy)
            stats.gpu_bytes = kernels.gpu_bytes
            put_tiles(g_map, region, bt, g_t)
            return
        # host blur in bands of BLUR_BAND_TILES tile rows (bounded temporaries), each over the
        # bounding boxes of its runs of blurred tile columns (split at gaps of more than
        # BLUR_GAP_TILES: an incremental render's tiles lie scattered over the map) with n
        # cells of context around them
        bty = bt // region.tiles_x
        for band in range(int(bty.min()), int(bty.max()) + 1, BLUR_BAND_TILES):
            in_band = (bty >= band) & (bty < band + BLUR_BAND_TILES)
            if not in_band.any():
                continue
            band_tiles = bt[in_band]
            cols = np.unique(band_tiles % region.tiles_x)
            cuts = cols[1:][np.diff(cols) > BLUR_GAP_TILES + 1]
            run = np.searchsorted(cuts, band_tiles % region.tiles_x, side="right")
            for j in range(cuts.size + 1):
                self._blur_box(region, r_map, g_map, band_tiles[run == j], n)

    @staticmethod
    def _blur_box(region: Region, r_map: NDArray[np.uint8], g_map: NDArray[np.uint8],
                  tiles: NDArray[np.int64], n: int) -> None:
        """Host blur of ``tiles`` (one band's run) over their bounding box."""
        btx = tiles % region.tiles_x
        bx0, bx1 = int(btx.min()), int(btx.max()) + 1
        bty = tiles // region.tiles_x
        by0, by1 = int(bty.min()), int(bty.max()) + 1
        y0, y1, x0, x1 = by0 * TILE, by1 * TILE, bx0 * TILE, bx1 * TILE
        r_win = np.zeros((y1 - y0 + 2 * n, x1 - x0 + 2 * n), dtype=np.uint8)
        sy0, sy1 = max(y0 - n, 0), min(y1 + n, region.height)
        sx0, sx1 = max(x0 - n, 0), min(x1 + n, region.width)
        r_win[sy0 - (y0 - n):sy1 - (y0 - n), sx0 - (x0 - n):sx1 - (x0 - n)] = \
            r_map[sy0:sy1, sx0:sx1]
        g_win = reference.blur_window(r_win, n)
        lx, ly = tiles % region.tiles_x - bx0, tiles // region.tiles_x - by0
        put_tiles(g_map, region, tiles,
                   g_win.reshape(by1 - by0, TILE, bx1 - bx0, TILE)[ly, :, lx, :])

    def _drawn_poses(self, drawn: tuple[NDArray[np.bool_], NDArray[np.float64]] | None,
                     poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """Poses to draw at: a submap that moved less than the thresholds keeps its old one.
        ``drawn`` is :func:`_as_drawn` of the last frame (None without one)."""
        if drawn is None or poses.shape[0] == 0:
            return poses
        same, old = drawn
        old = np.where(same[:, None], old, poses)
        opts = self.options
        dxy = np.hypot(poses[:, 0] - old[:, 0], poses[:, 1] - old[:, 1])
        dth = np.abs(np.remainder(poses[:, 2] - old[:, 2] + np.pi, 2 * np.pi) - np.pi)
        keep = same & (dxy < opts.move_threshold_m) & (dth < opts.turn_threshold_rad)
        return np.where(keep[:, None], old, poses)

    def _dirty_tiles(self, frame: _Frame, ids: list[SubmapId],
                     drawn: tuple[NDArray[np.bool_], NDArray[np.float64]] | None,
                     poses: NDArray[np.float64], region: Region
                     ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
        """Tiles to redraw, submaps (new numbering) whose entries must be rebuilt, and old
        submaps (old numbering) whose cached entries still hold."""
        same, old = drawn if drawn is not None else \
            (np.zeros(len(ids), dtype=bool), np.full((len(ids), 3), np.nan))
        changed = ~same | np.any(old != poses, axis=1)
        if ids == frame.ids:
            keep = ~changed
        else:
            current = set(ids)
            changed_ids = {ids[i] for i in np.flatnonzero(changed)}
            keep = np.array([k in current and k not in changed_ids for k in frame.ids],
                            dtype=bool)
        dirty = np.zeros(region.n_tiles, dtype=bool)
        if frame.e_sub.size and not keep.all():
            dirty[frame.e_tile[~keep[frame.e_sub]]] = True  # old footprints
        return dirty, changed, keep

    def _entries(self, table: SubmapTable, region: Region, subset: NDArray[np.int64] | None,
                 known: tuple[NDArray[np.int64], ...]) -> tuple[NDArray[np.int64], ...]:
        """All (submap, tile) entries of ``subset`` (all submaps when None), unsorted."""
        if subset is not None and subset.size == 0:
            z = np.zeros(0, dtype=np.int64)
            return z, z, z, z, z
        return self._entries_of(tile_lists(table, region, None, subset, known), table)

    @staticmethod
    def _entries_of(lists: TileLists, table: SubmapTable) -> tuple[NDArray[np.int64], ...]:
        tile = np.repeat(lists.tiles, lists.count)
        lbd = lists.lb - table.age[lists.sub]
        return lists.sub, tile, lbd, lists.bu, lists.bv

    def _lists(self, e: list[NDArray[np.int64]], table: SubmapTable, region: Region,
               dirty: NDArray[np.bool_]) -> TileLists:
        """Per-tile lists of the dirty tiles from the frame's entries."""
        sel = dirty[e[1]]
        sub, tile, lbd, bu, bv = (a[sel] for a in e)
        lb = lbd + table.age[sub]
        key = (tile << 31) | np.minimum(lb, (1 << 31) - 1)
        order = np.lexsort((sub, key))
        sub, tile, lb, bu, bv = sub[order], tile[order], lb[order], bu[order], bv[order]
        tiles = np.flatnonzero(dirty).astype(np.int64)
        start = np.searchsorted(tile, tiles, side="left")
        end = np.searchsorted(tile, tiles, side="right")
        return TileLists(tiles=tiles, start=start, count=end - start, sub=sub, lb=lb, bu=bu,
                         bv=bv)


def _pose_array(ids: list[SubmapId], poses: dict[SubmapId, NDArray[np.float64]]
                ) -> NDArray[np.float64]:
    """The ``(n, 3)`` poses of ``ids`` at once; one at a time only to name a malformed one."""
    try:
        arr = np.array([poses[k] for k in ids], dtype=np.float64)
        if arr.shape == (len(ids), 3):
            return arr
    except (ValueError, TypeError):
        pass
    if not ids:
        return np.zeros((0, 3), dtype=np.float64)
    for k in ids:
        p = np.asarray(poses[k], dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"MapBuilder.render: pose of {k} must be (x, y, theta), got "
                             f"shape {p.shape}")
    raise AssertionError("unreachable: every pose has shape (3,)")


def _block_facts(store: PackedSubmaps, subs: list[Submap]
                 ) -> tuple[tuple[NDArray[np.int64], ...], NDArray[np.int64]]:
    return known_block_tables(store, subs), min_uncertainties(store, subs)


def _as_drawn(frame: _Frame, ids: list[SubmapId], versions: list[tuple]
              ) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Which of ``ids`` the frame drew with the same grid, and at which pose (NaN if not)."""
    if ids == frame.ids and versions == frame.drawn_versions:  # the usual case: poses moved
        return np.ones(len(ids), dtype=bool), frame.drawn_poses
    at = np.array([frame.drawn_at.get(k, -1) for k in ids], dtype=np.int64)
    same = np.array([i >= 0 and frame.drawn_versions[i] == v
                     for i, v in zip(at.tolist(), versions, strict=True)], dtype=bool)
    old = np.full((len(ids), 3), np.nan)
    old[same] = frame.drawn_poses[at[same]]
    return same, old


def _writable(frame: _Frame) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """The frame's rasters to redraw in place, or copies of those something still holds.

    A render hands its frame's rasters out read-only (no copy); the next one writes into them
    only when nothing refers to them any more (the map it returned was dropped: any view of
    them holds its base, which ``sys.getrefcount`` counts), so a map someone keeps never
    changes under them, and an agent that drops its last map before rendering holds one
    raster of each channel, not two."""
    out = []
    for name in ("r", "g", "b"):
        raster = getattr(frame, name)
        if sys.getrefcount(raster) > 3:  # the frame's slot, ``raster`` and the argument
            raster = raster.copy()
        else:
            raster.setflags(write=True)
        out.append(raster)
    return out[0], out[1], out[2]
