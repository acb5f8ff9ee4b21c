"""A grid channel on the wire: one zstd frame of uint8 cells, its declared size checked before
anything is decompressed (a zstd bomb costs nothing), optionally 2-bit packed when trinary,
optionally against a raw-content dictionary (delta grids). docs/protocol.md, "SubmapGrid".
"""

from __future__ import annotations

from typing import Any

import numpy as np
import zstandard
from numpy.typing import NDArray

ZSTD_LEVEL = 3


class GridError(ValueError):
    """A submap grid's channels do not decompress to its size (the decoder's reason "grid")."""


def _check_declared(data: bytes, expected: int, what: str) -> None:
    """A frame's header must declare ``expected`` content bytes (checked without decoding)."""
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as exc:
        raise GridError(f"{what}: not a zstd frame ({exc})") from None
    if declared != expected:
        shown = "unknown" if declared < 0 else str(declared)
        raise GridError(f"{what}: frame declares {shown} bytes, grid needs {expected}")


def raw_dictionary(content: bytes) -> zstandard.ZstdCompressionDict:
    """``content`` as a zstd raw-content dictionary (a prefix the frame may copy from)."""
    return zstandard.ZstdCompressionDict(content, dict_type=zstandard.DICT_TYPE_RAWCONTENT)


def _decompress_channel(data: bytes, expected: int, what: str,
                        dictionary: bytes | None = None) -> NDArray[np.uint8]:
    """Decompress one zstd frame that must hold exactly ``expected`` bytes (``dictionary``: the
    raw content it was compressed against, for a delta grid).

    The frame header's declared content size is checked before decompressing: the decompressor
    allocates what the header declares, so a header claiming gigabytes must never reach it.
    """
    _check_declared(data, expected, what)
    kwargs: dict[str, Any] = {"max_window_size": 1 << 23}
    if dictionary is not None:
        kwargs["dict_data"] = raw_dictionary(dictionary)
    try:
        raw = zstandard.ZstdDecompressor(**kwargs).decompress(
            data, max_output_size=expected, allow_extra_data=False
        )
    except zstandard.ZstdError as exc:
        raise GridError(f"{what}: corrupt zstd frame ({exc})") from None
    if len(raw) != expected:
        raise GridError(f"{what}: decompressed to {len(raw)} bytes, grid needs {expected}")
    return np.frombuffer(raw, dtype=np.uint8)


def compress_bytes(data: bytes, level: int = ZSTD_LEVEL, dictionary: bytes | None = None
                   ) -> bytes:
    """One zstd frame with content size and checksum (against ``dictionary``, raw content,
    when given; no dictionary id is written: the grid's ``base`` names what it was)."""
    if dictionary is None:
        cctx = zstandard.ZstdCompressor(level=level, write_checksum=True,
                                        write_content_size=True)
    else:
        cctx = zstandard.ZstdCompressor(level=level, write_checksum=True,
                                        write_content_size=True, write_dict_id=False,
                                        dict_data=raw_dictionary(dictionary))
    return cctx.compress(data)


def decompress_bounded(data: bytes, max_bytes: int) -> bytes:
    """One zstd frame that declares its content size, at most ``max_bytes``: the declared size
    is checked before the decompressor allocates it (a zstd bomb costs nothing), and nothing
    may follow the frame. Raises ValueError (with the zstd error's text) otherwise."""
    try:
        declared = zstandard.frame_content_size(data)
        if not 0 <= declared <= max_bytes:
            shown = "unknown" if declared < 0 else str(declared)
            raise ValueError(f"declares {shown} bytes, not 0 to {max_bytes}")
        return zstandard.ZstdDecompressor(max_window_size=1 << 23).decompress(
            data, max_output_size=declared, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise ValueError(f"corrupt zstd frame ({exc})") from None


def compress_channel(channel: NDArray[np.uint8], level: int = ZSTD_LEVEL) -> bytes:
    """One uint8 channel (row-major) as a zstd frame with content size and checksum."""
    return compress_bytes(np.ascontiguousarray(channel, dtype=np.uint8).tobytes(), level)


#: the cell values a ``trinary2`` occupancy channel can hold, by 2-bit code (3 is invalid)
TRINARY_VALUES = np.array([0, 128, 255], dtype=np.uint8)


def pack_trinary(channel: NDArray[np.uint8]) -> bytes | None:
    """Four cells a byte (first cell in the low bits; codes index :data:`TRINARY_VALUES`), or
    None when a cell holds another value (then the channel is sent as it is).

    Why: the front-end's occupancy is trinary (free / unknown / occupied), and a quarter of
    the bytes gives zstd less to chew on (docs/BENCHMARKS.md, "choices").
    """
    flat = np.ascontiguousarray(channel, dtype=np.uint8).ravel()
    codes = np.searchsorted(TRINARY_VALUES, flat).astype(np.uint8)
    if not np.array_equal(TRINARY_VALUES[np.minimum(codes, 2)], flat):
        return None
    quads = np.zeros((len(flat) + 3) // 4 * 4, dtype=np.uint8)
    quads[: len(flat)] = codes
    q = quads.reshape(-1, 4)
    return (q[:, 0] | (q[:, 1] << 2) | (q[:, 2] << 4) | (q[:, 3] << 6)).astype(np.uint8).tobytes()


def unpack_trinary(packed: NDArray[np.uint8], cells: int, what: str) -> NDArray[np.uint8]:
    """The inverse of :func:`pack_trinary`; a 2-bit code of 3 is a :class:`GridError`."""
    codes = np.stack([(packed >> s) & 3 for s in (0, 2, 4, 6)], axis=1).ravel()[:cells]
    if (codes == 3).any():
        raise GridError(f"{what}: trinary cell code 3 at cell {int(np.argmax(codes == 3))}")
    return TRINARY_VALUES[codes]


def compress_occupancy(channel: NDArray[np.uint8], level: int = ZSTD_LEVEL
                       ) -> tuple[bytes, str]:
    """The occupancy channel as a zstd frame, 2-bit packed when it is trinary; returns the
    frame and its ``packing`` (``trinary2`` or ``raw``)."""
    packed = pack_trinary(channel)
    if packed is None:
        return compress_channel(channel, level), "raw"
    return compress_bytes(packed, level), "trinary2"
