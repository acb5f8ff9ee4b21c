"""Submap channels packed back to back into two flat byte stores (R and B), with offsets.

The paper keeps every submap resident as a texture; here they live in two storage buffers (or,
for the NumPy path, two arrays) so that a render uploads nothing that has not changed: a new
submap or a new revision is appended, and the store is compacted (rebuilt from the submaps of
the current render only) when it runs out of room. That rebuild is also what keeps a sliding
window's memory bounded: only the submaps the window needs are ever packed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.submap import Submap, SubmapId


class ByteSink(Protocol):
    """Where packed bytes go: host arrays or GPU buffers."""

    def allocate(self, capacity: int) -> None: ...

    def write(self, offset: int, r: NDArray[np.uint8], b: NDArray[np.uint8]) -> None: ...


class HostSink:
    """Packed channels in NumPy arrays (the reference path)."""

    def __init__(self) -> None:
        self.r = np.zeros(0, dtype=np.uint8)
        self.b = np.zeros(0, dtype=np.uint8)

    def allocate(self, capacity: int) -> None:
        self.r = np.full(capacity, 128, dtype=np.uint8)
        self.b = np.zeros(capacity, dtype=np.uint8)

    def write(self, offset: int, r: NDArray[np.uint8], b: NDArray[np.uint8]) -> None:
        self.r[offset:offset + r.size] = r
        self.b[offset:offset + b.size] = b


@dataclass(slots=True)
class _Slot:
    offset: int
    nbytes: int
    version: tuple


def _version(sm: Submap) -> tuple:
    return (sm.revision, sm.shape, id(sm.occupancy), id(sm.vertical))


def _align(n: int) -> int:
    return (n + 3) & ~3


class PackedSubmaps:
    """Keeps a sink's contents equal to the submaps asked for, rewriting only what changed."""

    def __init__(self, sink: ByteSink, limit_bytes: int) -> None:
        self.sink = sink
        self.limit = int(limit_bytes)
        self.capacity = 0
        self.used = 0
        self.slots: dict[SubmapId, _Slot] = {}
        self.bytes_written = 0

    def sync(self, submaps: list[Submap]) -> NDArray[np.int64]:
        """Offsets of ``submaps`` in the store, uploading the new and the changed ones."""
        stale = [sm for sm in submaps
                 if (slot := self.slots.get(sm.id)) is None or slot.version != _version(sm)]
        need = sum(_align(sm.occupancy.size) for sm in stale)
        if stale and self.used + need > self.capacity:
            self._rebuild(submaps)
        else:
            for sm in stale:
                self._put(sm, self.used)
        return np.array([self.slots[sm.id].offset for sm in submaps], dtype=np.int64)

    def _rebuild(self, submaps: list[Submap]) -> None:
        total = sum(_align(sm.occupancy.size) for sm in submaps)
        if total > self.limit:
            raise ValueError(f"MapBuilder: the {len(submaps)} submaps this render needs hold "
                             f"{total / 2**20:.1f} MiB per channel, over the "
                             f"{self.limit / 2**20:.1f} MiB the store may use; render a "
                             f"smaller window")
        self.capacity = min(self.limit, max(4096, int(total * 1.5)))
        self.sink.allocate(self.capacity)
        self.slots.clear()
        self.used = 0
        for sm in submaps:
            self._put(sm, self.used)

    def _put(self, sm: Submap, offset: int) -> None:
        n = sm.occupancy.size
        r = np.ascontiguousarray(sm.occupancy).reshape(-1)
        b = np.ascontiguousarray(sm.vertical).reshape(-1)
        pad = _align(n) - n
        if pad:
            r = np.concatenate([r, np.full(pad, 128, np.uint8)])
            b = np.concatenate([b, np.zeros(pad, np.uint8)])
        self.sink.write(offset, r, b)
        self.bytes_written += 2 * r.size
        self.slots[sm.id] = _Slot(offset=offset, nbytes=r.size, version=_version(sm))
        self.used = max(self.used, offset + r.size)
