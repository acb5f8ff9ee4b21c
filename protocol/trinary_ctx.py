"""The ``trinary-ctx`` occupancy packing: trinary cells sorted by their causal context, then one
zstd frame (docs/protocol.md, "SubmapGrid", and the measured options in "Grid coding").

Each cell's context is its four already-decoded neighbours (left, up-left, up, up-right; cells
outside the grid count as unknown): 81 contexts. The cells are listed context by context, and
within a context in wavefront order (step ``t = x + 2 y``, then ``y``), so the decoder can
rebuild them one wavefront step at a time: every neighbour of a cell of step ``t`` belongs to an
earlier step. Grouping cells of one context puts long runs of equal codes side by side, which
zstd compresses better than the row-major packing (``trinary2``).

Frame content: 81 little-endian uint32 context counts, then the sorted codes packed four a byte
as in :func:`protocol.channels.pack_trinary`. The decoder checks the frame's declared size
before inflating (as every grid channel), that the counts add up to the cells, and that no
context is drawn past its count. Vectorised NumPy: the encoder is one sort; the decoder loops
over the ``width + 2 * height`` wavefront steps, never over cells, and remembers the last 64
frames it encoded or decoded (the same grid is validated by sender, store and receiver).
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

from protocol.channels import (
    TRINARY_VALUES,
    GridError,
    _decompress_channel,
    compress_bytes,
    pack_trinary,
    unpack_trinary,
)

CONTEXTS = 81
_HEADER = 4 * CONTEXTS
_UNKNOWN_CODE = 1
#: frames recently encoded or decoded and their cells: a grid is validated where it is built,
#: stored, received and resolved, and the decoder's wavefront loop costs more than zstd's
_CACHE_SIZE = 64
_cache: OrderedDict[tuple[bytes, int, int], NDArray[np.uint8]] = OrderedDict()
_cache_lock = threading.Lock()


def _remember(key: tuple[bytes, int, int], cells: NDArray[np.uint8]) -> NDArray[np.uint8]:
    cells = cells.copy()
    cells.setflags(write=False)
    with _cache_lock:
        _cache[key] = cells
        _cache.move_to_end(key)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return cells


def content_bytes(cells: int) -> int:
    """Bytes a ``trinary-ctx`` frame decompresses to for a grid of ``cells`` cells."""
    return _HEADER + (cells + 3) // 4


def _codes(channel: NDArray[np.uint8]) -> NDArray[np.uint8] | None:
    codes = np.searchsorted(TRINARY_VALUES, channel).astype(np.uint8)
    if not np.array_equal(TRINARY_VALUES[np.minimum(codes, 2)], channel):
        return None
    return codes


def _contexts(codes: NDArray[np.uint8]) -> NDArray[np.int64]:
    h, w = codes.shape
    p = np.full((h + 1, w + 2), _UNKNOWN_CODE, dtype=np.int64)
    p[1:, 1:-1] = codes
    left, upleft, up, upright = p[1:, :-2], p[:-1, :-2], p[:-1, 1:-1], p[:-1, 2:]
    return ((left * 3 + upleft) * 3 + up) * 3 + upright


def encode(channel: NDArray[np.uint8], level: int) -> bytes | None:
    """``channel`` (``(height, width)``, values 0/128/255) as a ``trinary-ctx`` zstd frame, or
    None when a cell holds another value."""
    codes = _codes(np.ascontiguousarray(channel, dtype=np.uint8))
    if codes is None:
        return None
    h, w = codes.shape
    ctx = _contexts(codes).ravel()
    yy, xx = np.indices((h, w))
    order = np.lexsort((yy.ravel(), (xx + 2 * yy).ravel(), ctx))
    counts = np.bincount(ctx, minlength=CONTEXTS).astype("<u4")
    packed = pack_trinary(TRINARY_VALUES[codes.ravel()[order]])
    assert packed is not None
    frame = compress_bytes(counts.tobytes() + packed, level)
    _remember((frame, h, w), TRINARY_VALUES[codes])
    return frame


def decode(data: bytes, height: int, width: int, what: str = "occupancy") -> NDArray[np.uint8]:
    """The ``(height, width)`` occupancy a ``trinary-ctx`` frame holds; :class:`GridError` when
    the frame is not exactly such a grid (wrong size, corrupt, inconsistent counts)."""
    with _cache_lock:
        hit = _cache.get((bytes(data), height, width))
    if hit is not None:
        return hit
    n = height * width
    raw = _decompress_channel(data, content_bytes(n), what)
    counts = raw[:_HEADER].view("<u4").astype(np.int64)
    if int(counts.sum()) != n:
        raise GridError(f"{what}: context counts add up to {int(counts.sum())}, "
                        f"grid has {n} cells")
    packed = raw[_HEADER:]
    sym = np.stack([(packed >> s) & 3 for s in (0, 2, 4, 6)], axis=1).ravel()[:n]
    if (sym == 3).any():
        raise GridError(f"{what}: trinary cell code 3 at sorted cell {int(np.argmax(sym == 3))}")
    ends = np.cumsum(counts)
    ptr = ends - counts
    w2 = width + 2
    p = np.full((height + 1) * w2, _UNKNOWN_CODE, dtype=np.int64)  # padded, flat
    yy, xx = np.indices((height, width))
    step = (xx + 2 * yy).ravel()
    order = np.lexsort((yy.ravel(), step))  # cells by wavefront step, then row
    at = ((yy.ravel() + 1) * w2 + xx.ravel() + 1)[order]  # their flat index in ``p``
    bounds = np.searchsorted(step[order], np.arange(width + 2 * (height - 1) + 1))
    offsets = np.array([-1, -w2 - 1, -w2, -w2 + 1])
    weights = np.array([27, 9, 3, 1])
    last = n - 1
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        idx = at[a:b]
        k = p[idx[:, None] + offsets] @ weights
        o = np.argsort(k, kind="stable")
        ks = k[o]
        src = ptr[ks] + np.arange(b - a) - np.searchsorted(ks, ks, side="left")
        p[idx[o]] = sym[np.minimum(src, last)]
        ptr += np.bincount(k, minlength=CONTEXTS)
    if not np.array_equal(ptr, ends):  # an overdrawn context took cells of the next one
        raise GridError(f"{what}: a context holds fewer cells than the grid draws from it")
    cells = TRINARY_VALUES[p.reshape(height + 1, w2)[1:, 1:-1]]
    return _remember((bytes(data), height, width), cells)


def recompress(packed2: bytes, height: int, width: int, level: int) -> bytes:
    """A ``trinary2``-packed occupancy (what a delta grid carries) as a ``trinary-ctx`` frame."""
    n = height * width
    cells = unpack_trinary(np.frombuffer(packed2, dtype=np.uint8), n, "occupancy")
    frame = encode(cells.reshape(height, width), level)
    assert frame is not None
    return frame


__all__ = ["CONTEXTS", "content_bytes", "encode", "decode", "recompress"]
