"""Submaps resident in pools (host arrays or GPU textures), rewritten only where they changed.

The paper keeps every submap resident as a texture; here a *sink* holds the ones a render
draws, so that a render uploads nothing that has not changed. :class:`PackedSubmaps` decides
what is stale, appends new submaps and new revisions, and compacts (rebuilds from the submaps
asked for only) when a pool is full. Its pools are bounded (``resident_bytes``): a render
whose tiles read more grids than that draws them in batches that each fit
(:mod:`.batches`), so the store holds a working set, not the map. Each sink chooses its own
layout:

- :class:`HostSink` (the NumPy reference) cuts each submap into 16 x 16 blocks and stores only
  the blocks that hold anything (about half of a laser submap's bounding box is unseen):
  ``index`` holds, per submap, its blocks row-major as pairs ``(r_block, b_block)`` (``NONE``
  when not stored); block ``k`` of a pool occupies ``[256 k, 256 k + 256)``, cell
  ``(row, col)`` of a block at ``16 row + col``.
- the GPU sink (:mod:`.gpu`) stores every cell of every grid densely, R and B side by side,
  which makes a cell one texel fetch for the shader.

Whatever the sink, the per-submap facts the tile lists need (which 8 x 8 blocks were ever
seen, the least uncertainty) are computed here, from the grid.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.ranges import FreeRanges
from protocol.submap import UNKNOWN, Submap, SubmapId

BLOCK = 16
BLOCK_CELLS = BLOCK * BLOCK
NONE = 0xFFFFFFFF


@dataclass(slots=True)
class Packed:
    """A submap cut into 16 x 16 blocks (the ones that hold anything)."""

    r: NDArray[np.uint8]  # (n_r, 256) stored R blocks
    b: NDArray[np.uint8]
    r_local: NDArray[np.int64]  # per block of the grid: stored R block number or -1
    b_local: NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class Dense:
    """How a dense sink (the GPU's) stores a grid: R only, two cells per 2-byte unit, when its
    B channel is all 0 (no vertical structure seen: every laser-only submap), else R and B."""

    r_only: bool


TEXEL_UNITS = 4
"""2-byte units per texel of a dense sink's texture (rgba16uint)."""


def dense_units(cells: int | NDArray[np.int64], r_only: bool | NDArray[np.bool_]
                ) -> int | NDArray[np.int64]:
    """2-byte units a dense sink gives a grid of ``cells`` cells: one a cell, one per two for
    R only (:class:`Dense`), rounded up to whole texels (so the offsets' two low bits are
    free for the layout flag). Elementwise on arrays."""
    units = -(-cells // (1 + r_only))
    return -(-units // TEXEL_UNITS) * TEXEL_UNITS


class Sink(Protocol):
    """Where submaps go. Pools are counted in the sink's own units (blocks, cells...)."""

    unit_bytes: tuple[int, ...]
    """Bytes per unit of each pool (for the memory figures and messages)."""
    needs_blocks: bool
    """Whether :meth:`sizes` and :meth:`write` read the :class:`Packed` blocks (else they get
    a :class:`Dense` and use the submap's grid)."""

    def limits(self, limit_bytes: int) -> tuple[int, ...]:
        """Units each pool may hold under a store limit of ``limit_bytes``."""
        ...

    def sizes(self, sm: Submap, p: Packed | Dense) -> tuple[int, ...]:
        """Units of each pool that ``sm`` takes."""
        ...

    def allocate(self, caps: tuple[int, ...]) -> None:
        """Drop everything and make room for ``caps`` units per pool."""
        ...

    def write(self, at: tuple[int, ...], sm: Submap, p: Packed | Dense) -> int:
        """Store ``sm`` at units ``at``; returns the offset the kernels address it by."""
        ...


class HostSink:
    """Blocks in NumPy arrays (the reference path): R blocks, B blocks, block-table pairs."""

    unit_bytes = (BLOCK_CELLS, BLOCK_CELLS, 8)
    needs_blocks = True

    def __init__(self) -> None:
        self.allocate((0, 0, 0))

    def limits(self, limit_bytes: int) -> tuple[int, ...]:
        blocks = int(limit_bytes) // BLOCK_CELLS
        return blocks, blocks, 1 << 40

    def sizes(self, sm: Submap, p: Packed) -> tuple[int, ...]:
        return p.r.shape[0], p.b.shape[0], p.r_local.size

    def allocate(self, caps: tuple[int, ...]) -> None:
        r_blocks, b_blocks, index_pairs = caps
        self.r = np.full(max(r_blocks, 1) * BLOCK_CELLS, UNKNOWN, dtype=np.uint8)
        self.b = np.zeros(max(b_blocks, 1) * BLOCK_CELLS, dtype=np.uint8)
        self.index = np.full((max(index_pairs, 1), 2), NONE, dtype=np.uint32)

    def write(self, at: tuple[int, ...], sm: Submap, p: Packed) -> int:
        r_at, b_at, i_at = at
        self.r[r_at * BLOCK_CELLS:r_at * BLOCK_CELLS + p.r.size] = p.r.reshape(-1)
        self.b[b_at * BLOCK_CELLS:b_at * BLOCK_CELLS + p.b.size] = p.b.reshape(-1)
        index = self.index[i_at:i_at + p.r_local.size]
        index[:, 0] = np.where(p.r_local >= 0, p.r_local + r_at, NONE)
        index[:, 1] = np.where(p.b_local >= 0, p.b_local + b_at, NONE)
        return i_at


@dataclass(slots=True)
class _Slot:
    """Where a resident submap's cells are, and which grid they are."""

    offset: int
    version: tuple
    at: tuple[int, ...]
    """First unit of each pool it takes."""
    size: tuple[int, ...]


@dataclass(slots=True)
class _Facts:
    """What the tile lists need of a submap (resident or not), from its grid."""

    version: tuple
    known_shape: tuple[int, int]
    """Shape of the :func:`seen_table` of the submap's grid, held in the store's flat array
    of tables from ``known_at`` (``PackedSubmaps.known_flat``)."""
    min_uncertainty: int
    """The smallest ``127 - min(|R - 128|, 127)`` of the submap's known cells: no cell of it
    can cost less than that much uncertainty, which tightens the shader's lower bounds."""
    b_empty: bool
    """Whether every B cell is 0 (a dense sink then stores R only: :class:`Dense`)."""
    known_at: int = -1

    @property
    def known_size(self) -> int:
        return self.known_shape[0] * self.known_shape[1]


KNOWN_BLOCK = 8
"""Side (cells) of the blocks of a submap's seen-block table. The tile lists drop a (tile,
submap) pair when every block its tile reaches is unseen; 8 rather than the storage's 16
drops more pairs for tables 4x larger (docs/choices.md)."""
KNOWN_SHIFT = KNOWN_BLOCK.bit_length() - 1


def seen_table(occupancy: NDArray[np.uint8]) -> NDArray[np.int32]:
    """Summed-area table ``(bh + 1, bw + 1)`` of the KNOWN_BLOCK-cell blocks of a grid that
    hold a seen (not UNKNOWN) cell."""
    h, w = occupancy.shape
    bh, bw = -(-h // KNOWN_BLOCK), -(-w // KNOWN_BLOCK)
    pad = np.full((bh * KNOWN_BLOCK, bw * KNOWN_BLOCK), UNKNOWN, dtype=np.uint8)
    pad[:h, :w] = occupancy
    seen = (pad != UNKNOWN).reshape(bh, KNOWN_BLOCK, bw, KNOWN_BLOCK).any(axis=(1, 3))
    known = np.zeros((bh + 1, bw + 1), dtype=np.int32)
    known[1:, 1:] = seen.cumsum(0).cumsum(1)
    return known


def least_uncertainty(occupancy: NDArray[np.uint8]) -> int:
    """The smallest ``127 - min(|R - 128|, 127)`` over the grid's seen cells (127 if none)."""
    seen = occupancy != UNKNOWN
    if not seen.any():
        return 127
    certainty = np.abs(occupancy[seen].astype(np.int16) - UNKNOWN).max()
    return 127 - min(int(certainty), 127)


def submap_version(sm: Submap) -> tuple:
    """What tells two states of a submap apart for the builder's caches: its revision, shape,
    frame and stamp, and which arrays hold its cells (for a submap held compressed,
    ``agent.runtime.packed_submaps``, the key of its packed cells: decoding makes new arrays)."""
    packed = getattr(sm, "cells_key", None)
    if packed is not None:
        return (sm.revision, sm.shape, sm.origin, sm.resolution, sm.stamp, packed)
    occ = sm.occupancy
    return (sm.revision, occ.shape, sm.origin, sm.resolution, sm.stamp, id(occ),
            id(sm.vertical))


def blocks_of(sm: Submap) -> Packed:
    """Cut a submap into 16 x 16 blocks and keep the ones that hold anything."""
    h, w = sm.shape
    bh, bw = -(-h // BLOCK), -(-w // BLOCK)
    r = np.full((bh * BLOCK, bw * BLOCK), UNKNOWN, dtype=np.uint8)
    b = np.zeros((bh * BLOCK, bw * BLOCK), dtype=np.uint8)
    r[:h, :w] = sm.occupancy
    b[:h, :w] = sm.vertical
    rb = r.reshape(bh, BLOCK, bw, BLOCK).transpose(0, 2, 1, 3).reshape(bh * bw, BLOCK_CELLS)
    bb = b.reshape(bh, BLOCK, bw, BLOCK).transpose(0, 2, 1, 3).reshape(bh * bw, BLOCK_CELLS)
    r_keep = (rb != UNKNOWN).any(axis=1)
    b_keep = bb.any(axis=1)
    r_local = np.where(r_keep, np.cumsum(r_keep) - 1, -1)
    b_local = np.where(b_keep, np.cumsum(b_keep) - 1, -1)
    return Packed(r=rb[r_keep], b=bb[b_keep], r_local=r_local, b_local=b_local)


def _pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


SMALL_BYTES = 8 * 2**20
"""A store whose submaps need less than this grows in powers of two; past it the store is
allocated at its resident bound at once and kept: every size a GPU allocator places in its
blocks stays resident once written, so few sizes, and none given back."""


class PackedSubmaps:
    """Keeps the submaps asked for resident in a sink's pools, uploading only those new to it,
    and the per-submap facts (seen blocks, least uncertainty) of the submaps noted.

    The pools hold ``resident_bytes`` (default ``limit_bytes``) of grids: a grid that finds
    no free range evicts the submaps least recently asked for (never one asked for in the same
    call) and takes their room; only when no room can be made that way (fragmented, or the
    call asks for more) are the pools rebuilt from the submaps asked for. ``limit_bytes`` is
    the hard bound: one call asking for more is refused."""

    def __init__(self, sink: Sink, limit_bytes: int, resident_bytes: int | None = None) -> None:
        self.sink = sink
        self.limit_bytes = int(limit_bytes)
        self.limits = sink.limits(self.limit_bytes)
        self.resident_bytes = self.limit_bytes if resident_bytes is None \
            else min(int(resident_bytes), self.limit_bytes)
        self.soft = sink.limits(self.resident_bytes)
        self._small = sink.limits(SMALL_BYTES)
        n = len(self.limits)
        self.cap = (0,) * n
        self.free = [FreeRanges(0) for _ in range(n)]
        self.slots: OrderedDict[SubmapId, _Slot] = OrderedDict()
        """Resident submaps, least recently asked for first."""
        self.facts: dict[SubmapId, _Facts] = {}
        self.bytes_written = 0
        self.rebuilds = 0
        self.generation = 0
        """Counts changes of ``facts``, so that tables derived from them can be cached."""
        self._tables: tuple | None = None
        self._last: tuple[list[SubmapId], list[tuple], int, NDArray[np.int64]] | None = None
        self._synced = 0
        """Counts changes of ``slots`` (for ``sync``'s shortcut)."""
        self._known = np.zeros(1 << 16, dtype=np.int32)
        """Every noted submap's seen-block table, one after the other from 0 to
        ``_known_used`` (``_Facts.known_at``); tables of forgotten facts stay until the array
        is compacted."""
        self._known_used = 0

    def note(self, submaps: list[Submap], versions: list[tuple], keep_only: bool = True
             ) -> None:
        """Compute the facts of ``submaps`` whose grid is new; ``keep_only``: forget the
        facts of every other submap (they are bounded by the submaps of one render)."""
        facts = self.facts
        for sm, v in zip(submaps, versions, strict=True):
            f = facts.get(sm.id)
            if f is None or f.version != v:
                occ = sm.occupancy
                known = seen_table(occ)
                if f is not None:
                    del facts[sm.id]  # its old table is not worth keeping through a compaction
                facts[sm.id] = _Facts(version=v, known_shape=known.shape,
                                      min_uncertainty=least_uncertainty(occ),
                                      b_empty=not sm.vertical.any(),
                                      known_at=self._keep_known(known))
                self.generation += 1
        if keep_only and len(facts) > len(submaps):
            wanted = {sm.id for sm in submaps}
            for k in [k for k in facts if k not in wanted]:
                del facts[k]
            self.generation += 1

    def _keep_known(self, known: NDArray[np.int32]) -> int:
        """Append a seen-block table to the flat array: when it is full, the live tables are
        moved to its start (into a new array a quarter larger than they need, if they
        would fill more than four fifths of it)."""
        n = known.size
        if self._known_used + n > self._known.size:
            live = sum(f.known_size for f in self.facts.values()) + n
            old = self._known
            new = old if 5 * live <= 4 * old.size else np.zeros(live + live // 4, np.int32)
            at = 0
            for f in sorted(self.facts.values(), key=lambda f: f.known_at):
                new[at:at + f.known_size] = old[f.known_at:f.known_at + f.known_size]
                f.known_at = at
                at += f.known_size
            self._known = new
            self._known_used = at
            self.generation += 1
        at = self._known_used
        self._known[at:at + n] = known.reshape(-1)
        self._known_used += n
        return at

    def sync(self, submaps: list[Submap], versions: list[tuple] | None = None
             ) -> NDArray[np.int64]:
        """The kernels' offsets of ``submaps``, uploading the new and the changed ones.

        ``versions``: a version tuple per submap that changes whenever its grid does (the
        builder's, which also covers what :func:`_version` reads); when the list is the same
        as the last call's, nothing can be stale and the offsets are returned at once."""
        ids = [sm.id for sm in submaps]
        if versions is not None and self._last is not None and self._last[0] == ids \
                and self._last[1] == versions and self._last[2] == self._synced:
            return self._last[3]
        vers = versions if versions is not None else [submap_version(sm) for sm in submaps]
        self.note(submaps, vers, keep_only=False)
        slots = self.slots
        stale = []
        for sm, v in zip(submaps, vers, strict=True):
            slot = slots.get(sm.id)
            if slot is not None and slot.version == v:
                slots.move_to_end(sm.id)
            else:
                if slot is not None:
                    self._evict(sm.id)
                stale.append(sm)
        if stale:
            packed = [self._pack(sm) for sm in stale]
            asked = set(ids)
            if any(2 * n > c for n, c in zip(self._need(stale, packed), self.cap, strict=True)):
                # most of the store changes (a batch of a render): the grids asked for that
                # are resident stay where they are and everything else leaves at once, not
                # one eviction at a time that fragments the pools; only when the stale grids
                # do not fit the room that makes is the store rebuilt, compacted
                if not self._replace(stale, packed, asked):
                    self._rebuild(submaps, dict(zip([s.id for s in stale], packed,
                                                    strict=True)))
                stale, packed = [], []
            for i, (sm, p) in enumerate(zip(stale, packed, strict=True)):
                at = self._room(self.sink.sizes(sm, p), asked)
                if at is None:
                    self._rebuild(submaps, dict(zip([s.id for s in stale[i:]], packed[i:],
                                                    strict=True)))
                    break
                self._put(sm, p, at)
        offsets = np.array([slots[k].offset for k in ids], dtype=np.int64)
        if versions is not None:
            self._last = (ids, list(versions), self._synced, offsets)
        return offsets

    def _replace(self, stale: list[Submap], packed: list[Packed | Dense],
                 asked: set[SubmapId]) -> bool:
        """Evict every submap not ``asked`` for and write ``stale`` into the room that frees,
        largest first. False, with nothing written, when the pools would have to grow (nothing
        evicted either) or the room is too fragmented for them (the evictions stand): the
        caller then rebuilds."""
        sizes = [self.sink.sizes(sm, p) for sm, p in zip(stale, packed, strict=True)]
        kept = [slot.size for k, slot in self.slots.items() if k in asked]
        need = [sum(s[i] for s in sizes + kept) for i in range(len(self.limits))]
        if self._caps(need) != self.cap:
            return False
        for k in [k for k in self.slots if k not in asked]:
            self._evict(k)
        free = [f.copy() for f in self.free]  # a trial on copies: the pools untouched
        order = sorted(range(len(stale)), key=lambda i: sizes[i], reverse=True)
        at: dict[int, tuple[int, ...]] = {}
        for i in order:
            taken = [f.take(n) for f, n in zip(free, sizes[i], strict=True)]
            if any(a is None for a in taken):
                return False
            at[i] = tuple(taken)  # type: ignore[arg-type]
        self.free = free
        for i in order:
            self._put(stale[i], packed[i], at[i])
        return True

    def _room(self, size: tuple[int, ...], keep: set[SubmapId]) -> tuple[int, ...] | None:
        """Units to write a grid of ``size`` at, evicting the least recently asked for
        submaps outside ``keep`` until every pool has a range for it (None: it cannot)."""
        while True:
            at = [f.take(n) for f, n in zip(self.free, size, strict=True)]
            if all(a is not None for a in at):
                return tuple(at)  # type: ignore[arg-type]
            for f, a, n in zip(self.free, at, size, strict=True):
                if a is not None:
                    f.give(a, n)
            victim = next((k for k in self.slots if k not in keep), None)
            if victim is None:
                return None
            self._evict(victim)

    def _evict(self, key: SubmapId) -> None:
        slot = self.slots.pop(key)
        for f, a, n in zip(self.free, slot.at, slot.size, strict=True):
            f.give(a, n)
        self._synced += 1

    def _pack(self, sm: Submap) -> Packed | Dense:
        if self.sink.needs_blocks:
            return blocks_of(sm)
        return Dense(r_only=self.facts[sm.id].b_empty)

    def dense_bytes(self, submaps: list[Submap], cells: NDArray[np.int64]) -> NDArray[np.int64]:
        """Bytes each submap (noted, ``cells`` cells) takes in a dense store: what a batch of
        tiles is budgeted by. 2 a cell, 1 for an R-only grid when the sink stores those (the
        block pools of the host sink take less than 2 a cell either way)."""
        if self.sink.needs_blocks:
            return 2 * dense_units(cells, False)
        half = np.array([self.facts[sm.id].b_empty for sm in submaps], dtype=bool)
        return 2 * dense_units(cells, half)

    def _need(self, submaps: list[Submap], packed: list[Packed | Dense]) -> list[int]:
        sizes = [self.sink.sizes(sm, p) for sm, p in zip(submaps, packed, strict=True)]
        return [sum(s[i] for s in sizes) for i in range(len(self.limits))]

    def _caps(self, need: list[int]) -> tuple[int, ...]:
        """Pool sizes for ``need`` units: powers of two while small, then the resident bound
        (or the need, when more), never less than now."""
        out = []
        for n, lim, soft, small, now in zip(need, self.limits, self.soft, self._small,
                                            self.cap, strict=True):
            bound = max(soft, n)
            want = _pow2(int(n * 1.25) + 64)
            out.append(min(lim, max(min(want if want <= small else bound, bound), now)))
        return tuple(out)

    def _rebuild(self, submaps: list[Submap], fresh: dict[SubmapId, Packed | Dense]) -> None:
        packed = [fresh[sm.id] if sm.id in fresh else self._pack(sm) for sm in submaps]
        need = self._need(submaps, packed)
        for n, lim, unit in zip(need, self.limits, self.sink.unit_bytes, strict=True):
            if n > lim:
                raise ValueError(f"MapBuilder: the {len(submaps)} submaps this render needs "
                                 f"take {n * unit / 2**20:.1f} MiB of a submap pool, over the "
                                 f"{lim * unit / 2**20:.1f} MiB the store may use "
                                 f"(store_limit_mb); render a smaller window")
        cap = self._caps(need)
        if cap != self.cap:
            self.cap = cap
            self.sink.allocate(cap)
        self.rebuilds += 1
        self.slots.clear()
        self.free = [FreeRanges(c) for c in cap]
        for sm, p in zip(submaps, packed, strict=True):
            at = tuple(f.take(n) for f, n in zip(self.free, self.sink.sizes(sm, p), strict=True))
            self._put(sm, p, at)  # type: ignore[arg-type]

    def _put(self, sm: Submap, p: Packed | Dense, at: tuple[int, ...]) -> None:
        """Write ``sm``'s cells at units ``at`` (taken from the free ranges)."""
        size = self.sink.sizes(sm, p)
        offset = self.sink.write(at, sm, p)
        self.bytes_written += sum(n * u for n, u in zip(size, self.sink.unit_bytes, strict=True))
        self.slots[sm.id] = _Slot(offset=offset, version=submap_version(sm), at=at, size=size)
        self._synced += 1

    @property
    def known_flat(self) -> NDArray[np.int32]:
        """The noted submaps' seen-block tables, flattened (``_Facts.known_at``)."""
        return self._known[:self._known_used]

    @property
    def held_bytes(self) -> int:
        """Bytes of the pools allocated now (what the store holds, in use or not)."""
        return sum(c * u for c, u in zip(self.cap, self.sink.unit_bytes, strict=True))

    def derived(self, submaps: list[Submap], make):  # noqa: ANN001, ANN201
        """``make(self, submaps)``, reused while the same submaps are asked for and no fact
        changed (poses move every render, grids rarely: this keeps per-submap table
        building off the incremental path)."""
        key = (make, self.generation, tuple(sm.id for sm in submaps))
        if self._tables is None or self._tables[0] != key:
            self._tables = (key, make(self, submaps))
        return self._tables[1]


def min_uncertainties(store: PackedSubmaps, submaps: list[Submap]) -> NDArray[np.int64]:
    return np.array([store.facts[sm.id].min_uncertainty for sm in submaps], dtype=np.int64)


def known_block_tables(store: PackedSubmaps, submaps: list[Submap]
                       ) -> tuple[NDArray[np.int32], NDArray[np.int64], NDArray[np.int64]]:
    """The submaps' seen-block summed-area tables (:func:`seen_table`, blocks of KNOWN_BLOCK
    cells), flattened: ``(flat, base, pitch)`` so that table ``i`` entry ``[r, c]`` is
    ``flat[base[i] + r * pitch[i] + c]``."""
    facts = [store.facts[sm.id] for sm in submaps]
    base = np.array([f.known_at for f in facts], dtype=np.int64)
    pitch = np.array([f.known_shape[1] for f in facts], dtype=np.int64)
    return store.known_flat, base, pitch
