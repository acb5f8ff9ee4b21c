"""Submap channels packed as 16 x 16-cell blocks into flat pools, with per-submap block tables.

The paper keeps every submap resident as a texture; here they live in storage buffers (or, for
the NumPy path, arrays) so that a render uploads nothing that has not changed. Each submap is
cut into 16 x 16 blocks; a block whose R is all UNKNOWN is not stored at all (about half of a
laser submap's bounding box is unseen), nor is a block whose B is all 0, so 1000 submaps fit
lavapipe's 128 MiB per binding and the shader skips unseen blocks without reading them.

Layout: ``index`` holds, per submap, its blocks row-major as pairs ``(r_block, b_block)``
(``NONE`` when not stored); block ``k`` of a pool occupies bytes ``[256 k, 256 k + 256)``, cell
``(row, col)`` of a block at byte ``16 row + col``. A new submap or revision is appended; the
pools are compacted (rebuilt from the submaps of the current render only) when full. That
rebuild also keeps a sliding window's memory bounded: only the submaps it needs are packed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.submap import UNKNOWN, Submap, SubmapId

BLOCK = 16
BLOCK_CELLS = BLOCK * BLOCK
NONE = 0xFFFFFFFF


class BlockSink(Protocol):
    """Where packed blocks go: host arrays or GPU buffers."""

    def allocate(self, r_blocks: int, b_blocks: int, index_pairs: int) -> None: ...

    def write(self, r_at: int, r: NDArray[np.uint8], b_at: int, b: NDArray[np.uint8],
              index_at: int, index: NDArray[np.uint32]) -> None: ...


class HostSink:
    """Packed blocks in NumPy arrays (the reference path)."""

    def __init__(self) -> None:
        self.allocate(0, 0, 0)

    def allocate(self, r_blocks: int, b_blocks: int, index_pairs: int) -> None:
        self.r = np.full(max(r_blocks, 1) * BLOCK_CELLS, UNKNOWN, dtype=np.uint8)
        self.b = np.zeros(max(b_blocks, 1) * BLOCK_CELLS, dtype=np.uint8)
        self.index = np.full((max(index_pairs, 1), 2), NONE, dtype=np.uint32)

    def write(self, r_at: int, r: NDArray[np.uint8], b_at: int, b: NDArray[np.uint8],
              index_at: int, index: NDArray[np.uint32]) -> None:
        self.r[r_at * BLOCK_CELLS:r_at * BLOCK_CELLS + r.size] = r
        self.b[b_at * BLOCK_CELLS:b_at * BLOCK_CELLS + b.size] = b
        self.index[index_at:index_at + index.shape[0]] = index


@dataclass(slots=True)
class _Slot:
    index_at: int
    version: tuple
    known: NDArray[np.int32]
    """Summed-area table ``(bh + 1, bw + 1)`` of the submap's stored (not all-unknown) blocks."""
    min_uncertainty: int
    """The smallest ``127 - min(|R - 128|, 127)`` of the submap's known cells: no cell of it
    can cost less than that much uncertainty, which tightens the shader's lower bounds."""


@dataclass(slots=True)
class _Packed:
    r: NDArray[np.uint8]  # (n_r, 256) stored R blocks
    b: NDArray[np.uint8]
    r_local: NDArray[np.int64]  # per block of the grid: stored R block number or -1
    b_local: NDArray[np.int64]


def _version(sm: Submap) -> tuple:
    return (sm.revision, sm.shape, id(sm.occupancy), id(sm.vertical))


def blocks_of(sm: Submap) -> _Packed:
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
    return _Packed(r=rb[r_keep], b=bb[b_keep], r_local=r_local, b_local=b_local)


class PackedSubmaps:
    """Keeps a sink's pools equal to the submaps asked for, rewriting only what changed."""

    def __init__(self, sink: BlockSink, limit_bytes: int, r_bindings: int = 2) -> None:
        self.sink = sink
        self.limit_blocks = int(limit_bytes) // BLOCK_CELLS
        """Blocks one binding may hold (B pool); the R pool may span ``r_bindings`` of them."""
        self.r_limit_blocks = self.limit_blocks * r_bindings
        self.cap = (0, 0, 0)
        self.used = [0, 0, 0]  # r blocks, b blocks, index pairs
        self.slots: dict[SubmapId, _Slot] = {}
        self.bytes_written = 0
        self.generation = 0
        """Counts changes of ``slots``, so that tables derived from them can be cached."""
        self._tables: tuple | None = None

    def sync(self, submaps: list[Submap]) -> NDArray[np.int64]:
        """Block-table offsets of ``submaps``, uploading the new and the changed ones."""
        stale = [sm for sm in submaps
                 if (slot := self.slots.get(sm.id)) is None or slot.version != _version(sm)]
        if stale:
            packed = [blocks_of(sm) for sm in stale]
            need = [sum(p.r.shape[0] for p in packed), sum(p.b.shape[0] for p in packed),
                    sum(p.r_local.size for p in packed)]
            if any(u + n > c for u, n, c in zip(self.used, need, self.cap, strict=True)):
                self._rebuild(submaps, dict(zip([s.id for s in stale], packed, strict=True)))
            else:
                for sm, p in zip(stale, packed, strict=True):
                    self._put(sm, p)
        return np.array([self.slots[sm.id].index_at for sm in submaps], dtype=np.int64)

    def _rebuild(self, submaps: list[Submap], fresh: dict[SubmapId, _Packed]) -> None:
        packed = [fresh.get(sm.id) or blocks_of(sm) for sm in submaps]
        need = [sum(p.r.shape[0] for p in packed), sum(p.b.shape[0] for p in packed),
                sum(p.r_local.size for p in packed)]
        if need[0] > self.r_limit_blocks or need[1] > self.limit_blocks:
            raise ValueError(f"MapBuilder: the {len(submaps)} submaps this render needs hold "
                             f"{need[0] * BLOCK_CELLS / 2**20:.1f} MiB of R blocks, over the "
                             f"{self.r_limit_blocks * BLOCK_CELLS / 2**20:.1f} MiB the store "
                             f"may use; render a smaller window")
        self.cap = (min(self.r_limit_blocks, int(need[0] * 1.25) + 64),
                    min(self.limit_blocks, int(need[1] * 1.25) + 64), int(need[2] * 1.25) + 64)
        self.sink.allocate(*self.cap)
        self.slots.clear()
        self.used = [0, 0, 0]
        for sm, p in zip(submaps, packed, strict=True):
            self._put(sm, p)

    def _put(self, sm: Submap, p: _Packed) -> None:
        r_at, b_at, i_at = self.used
        index = np.empty((p.r_local.size, 2), dtype=np.uint32)
        index[:, 0] = np.where(p.r_local >= 0, p.r_local + r_at, NONE)
        index[:, 1] = np.where(p.b_local >= 0, p.b_local + b_at, NONE)
        self.sink.write(r_at, p.r.reshape(-1), b_at, p.b.reshape(-1), i_at, index)
        self.bytes_written += p.r.nbytes + p.b.nbytes + index.nbytes
        bh, bw = -(-sm.shape[0] // BLOCK), -(-sm.shape[1] // BLOCK)
        known = np.zeros((bh + 1, bw + 1), dtype=np.int32)
        known[1:, 1:] = (p.r_local >= 0).reshape(bh, bw).cumsum(0).cumsum(1)
        r = p.r.astype(np.int16)
        unc = 127 - np.minimum(np.abs(r - UNKNOWN), 127)
        seen = r != UNKNOWN
        min_unc = int(unc[seen].min()) if seen.any() else 127
        self.slots[sm.id] = _Slot(index_at=i_at, version=_version(sm), known=known,
                                  min_uncertainty=min_unc)
        self.used = [r_at + p.r.shape[0], b_at + p.b.shape[0], i_at + index.shape[0]]
        self.generation += 1

    def derived(self, submaps: list[Submap], make):  # noqa: ANN001, ANN201
        """``make(self, submaps)``, reused while the same submaps are asked for and no slot
        changed (poses move every render, grids rarely: this keeps per-submap table
        building off the incremental path)."""
        key = (make, self.generation, tuple(sm.id for sm in submaps))
        if self._tables is None or self._tables[0] != key:
            self._tables = (key, make(self, submaps))
        return self._tables[1]


def min_uncertainties(store: PackedSubmaps, submaps: list[Submap]) -> NDArray[np.int64]:
    return np.array([store.slots[sm.id].min_uncertainty for sm in submaps], dtype=np.int64)


def known_block_tables(store: PackedSubmaps, submaps: list[Submap]
                       ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The submaps' known-block summed-area tables, flattened: ``(flat, base, pitch)`` so that
    table ``i`` entry ``[r, c]`` is ``flat[base[i] + r * pitch[i] + c]``."""
    tables = [store.slots[sm.id].known for sm in submaps]
    sizes = np.array([t.size for t in tables], dtype=np.int64)
    base = np.cumsum(sizes) - sizes
    pitch = np.array([t.shape[1] for t in tables], dtype=np.int64)
    flat = np.concatenate([t.reshape(-1) for t in tables]).astype(np.int64) if tables \
        else np.zeros(0, dtype=np.int64)
    return flat, base, pitch
