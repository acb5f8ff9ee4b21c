"""Closed submaps held compressed: an agent's memory grows with the map's compressed size, not
with its cells (docs/agent.md, "Bounded memory").

A :class:`PackedSubmap` is a :class:`protocol.submap.Submap` whose two channels live as zstd
frames (level 1: about 0.5 ms to pack a typical submap, 0.1 ms to unpack); reading
``occupancy`` or ``vertical`` decodes them through one process-wide cache of decoded cells
bounded in bytes (:data:`CACHE_BYTES`, least recently used out first), so the matcher's repeated
reads of the same few submaps cost one decode. Cells are identical to the original's (lossless):
every consumer (matcher, builder, queries) reads them as before. Only closed submaps are packed:
an open one is replaced by its next revision within seconds.

Thread-safe: the agent's matcher reads submaps from a worker thread.
"""

from __future__ import annotations

import itertools
import threading
from collections import OrderedDict

import numpy as np
import zstandard
from numpy.typing import NDArray

from protocol.submap import Submap

LEVEL = 1
CACHE_BYTES = 48 * 2**20
"""Decoded cells kept at once (both channels), process-wide."""

_ids = itertools.count()
_lock = threading.Lock()
_cache: OrderedDict[int, tuple[NDArray[np.uint8], NDArray[np.uint8]]] = OrderedDict()
_cached_bytes = 0
_stats = {"decodes": 0, "hits": 0}


class PackedSubmap(Submap):
    """A submap whose cells are stored compressed and decoded on access (cached)."""

    __slots__ = ("_key", "_r", "_b", "_shape")

    def __post_init__(self) -> None:  # the setters below validated and packed the channels
        if self._shape[0] == 0 and self._shape[1] == 0:
            raise ValueError("submap channels must be 2-D and non-empty")
        Submap.__post_init__(self)

    @property  # type: ignore[override]
    def occupancy(self) -> NDArray[np.uint8]:
        return _decoded(self)[0]

    @occupancy.setter
    def occupancy(self, cells: NDArray[np.uint8]) -> None:
        self._r = _pack(self, cells)

    @property  # type: ignore[override]
    def vertical(self) -> NDArray[np.uint8]:
        return _decoded(self)[1]

    @vertical.setter
    def vertical(self, cells: NDArray[np.uint8]) -> None:
        self._b = _pack(self, cells)

    @property
    def shape(self) -> tuple[int, int]:  # without decoding
        return self._shape

    @property
    def cells_key(self) -> tuple[str, int]:
        """Names these cells for caches keyed by cell arrays (the builder's): decoding makes
        new arrays of the same cells each time one is evicted."""
        return ("packed", self._key)

    @property
    def packed_bytes(self) -> int:
        return len(self._r) + len(self._b)


def _pack(sm: PackedSubmap, cells: NDArray[np.uint8]) -> bytes:
    a = np.asarray(cells)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ValueError("submap channels must be uint8")
    try:
        if sm._shape != a.shape:
            raise ValueError(f"channel shapes differ: {sm._shape} vs {a.shape}")
    except AttributeError:  # the first channel set names the shape and the cache entry
        sm._shape = a.shape
        sm._key = next(_ids)
    _drop(sm._key)
    frame = zstandard.ZstdCompressor(level=LEVEL).compress(np.ascontiguousarray(a).tobytes())
    # the returned object keeps the worst-case buffer it was written into: copy it to its size
    return bytes(bytearray(frame))


def _drop(key: int) -> None:
    global _cached_bytes
    with _lock:
        held = _cache.pop(key, None)
        if held is not None:
            _cached_bytes -= held[0].nbytes + held[1].nbytes


def _decoded(sm: PackedSubmap) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    global _cached_bytes
    with _lock:
        held = _cache.get(sm._key)
        if held is not None:
            _cache.move_to_end(sm._key)
            _stats["hits"] += 1
            return held
    d = zstandard.ZstdDecompressor()
    r = np.frombuffer(d.decompress(sm._r), dtype=np.uint8).reshape(sm._shape)
    b = np.frombuffer(d.decompress(sm._b), dtype=np.uint8).reshape(sm._shape)
    with _lock:
        _stats["decodes"] += 1
        if sm._key not in _cache:
            _cache[sm._key] = (r, b)
            _cached_bytes += r.nbytes + b.nbytes
        while _cached_bytes > CACHE_BYTES and len(_cache) > 1:
            _, (er, eb) = _cache.popitem(last=False)
            _cached_bytes -= er.nbytes + eb.nbytes
    return r, b


def pack(submap: Submap) -> Submap:
    """``submap`` with its cells compressed when it is closed (else as it is)."""
    if not submap.closed or isinstance(submap, PackedSubmap):
        return submap
    return PackedSubmap(id=submap.id, resolution=submap.resolution, origin=submap.origin,
                        occupancy=submap.occupancy, vertical=submap.vertical,
                        stamp=submap.stamp, closed=True, revision=submap.revision)


def cache_stats() -> dict[str, int]:
    """Decodes, cache hits, and the bytes of decoded cells held now."""
    with _lock:
        return {**_stats, "cached_bytes": _cached_bytes, "cached": len(_cache)}
