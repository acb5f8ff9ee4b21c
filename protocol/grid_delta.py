"""A submap grid revision sent as a zstd delta against an earlier revision the receiver holds.

Why: an open submap is published every few seconds and then once more when it closes, and
each revision shares most of its cells with the one before (sizes in docs/BENCHMARKS.md,
section "choices"). Compressing the new revision with the earlier one's cells as a zstd
raw-content dictionary sends roughly what changed, and needs no new codec: the receiver
decompresses with the same dictionary.

The rule (see ``docs/protocol.md``, "Delta grids"):

- a delta only ever travels live; every store holds, and resync serves, full grids;
- the dictionaries are the base revision's occupancy and vertical channels *re-cut to the new
  revision's grid* (a submap's grid grows as the robot maps: the base is shifted by the
  integral cell offset between the origins and padded with unknown / zero), the occupancy
  packed like the new one's (``trinary2`` or ``raw``; a ``trinary-ctx`` grid's delta carries
  ``trinary2`` content and is re-sorted when resolved), so equal cells sit at equal offsets;
- the delta carries :class:`~protocol.messages.GridBase`: the base revision, a hash of the two
  dictionaries (a receiver holding another grid under that revision number refuses before
  decompressing), the zstd level of the full grid and the sender's tag over the full grid's
  envelope, so a receiver rebuilds, bit for bit, the envelope the sender stored, and stores
  that (:func:`protocol.envelope.rebuild_full`);
- a receiver without the base (it missed it live) refuses the delta (reason ``delta-base``);
  its digest still lists the older revision, so resync fetches the full grid.

Pure computation: no I/O, vectorised NumPy for the re-cut.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from protocol import trinary_ctx
from protocol.channels import (
    GridError,
    _decompress_channel,
    compress_bytes,
    compress_channel,
    pack_trinary,
)
from protocol.messages import BASE_HASH_BYTES, GridBase, SubmapGrid
from protocol.submap import Submap

UNKNOWN = 128  # occupancy of a cell nothing has seen (protocol.submap's convention)
_HASH_DOMAIN = b"magicmap-grid-base\0"
#: a re-cut is exact only when the origins differ by whole cells; beyond this (in cells) the
#: frames do not line up and no delta is made
_ALIGN_TOL = 1e-6


class DeltaError(ValueError):
    """A delta grid cannot be resolved with what the receiver holds. ``reason`` is
    ``delta-base`` (no such base revision, or its cells differ: fetch the full grid) or
    ``grid`` (the delta's frames are corrupt)."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def _offset(base_origin: float, origin: float, resolution: float) -> int | None:
    cells = (base_origin - origin) / resolution
    k = round(cells)
    return k if abs(cells - k) <= _ALIGN_TOL else None


def recut(channel: NDArray[np.uint8], base_origin: tuple[float, float],
          origin: tuple[float, float], resolution: float, shape: tuple[int, int],
          fill: int) -> NDArray[np.uint8] | None:
    """``channel`` (lower-left corner at ``base_origin``) on the grid of ``shape`` cells whose
    lower-left corner is ``origin``, same resolution; cells outside it are ``fill``. None when
    the origins are not a whole number of cells apart."""
    dx = _offset(base_origin[0], origin[0], resolution)
    dy = _offset(base_origin[1], origin[1], resolution)
    if dx is None or dy is None:
        return None
    h, w = shape
    out = np.full((h, w), fill, dtype=np.uint8)
    bh, bw = channel.shape
    x0, y0, x1, y1 = max(dx, 0), max(dy, 0), min(dx + bw, w), min(dy + bh, h)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = channel[y0 - dy:y1 - dy, x0 - dx:x1 - dx]
    return out


def dictionaries(base: Submap, grid: SubmapGrid) -> tuple[bytes, bytes] | None:
    """The occupancy and vertical dictionaries of ``base`` for ``grid``'s geometry and packing
    (what both ends compute alike), or None when the two grids cannot line up."""
    if not math.isclose(base.resolution, grid.resolution, rel_tol=1e-12):
        return None
    shape = (grid.height, grid.width)
    occ = recut(base.occupancy, base.origin, grid.origin, grid.resolution, shape, UNKNOWN)
    ver = recut(base.vertical, base.origin, grid.origin, grid.resolution, shape, 0)
    if occ is None or ver is None:
        return None
    occ_dict = pack_trinary(occ) if grid.packing != "raw" else None
    return (occ_dict if occ_dict is not None else occ.tobytes()), ver.tobytes()


def base_hash(occ_dict: bytes, ver_dict: bytes) -> bytes:
    """BLAKE2b-64 of the two dictionaries (lengths included, so they cannot trade bytes)."""
    h = hashlib.blake2b(_HASH_DOMAIN, digest_size=BASE_HASH_BYTES)
    for part in (occ_dict, ver_dict):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.digest()


def make_delta(full: SubmapGrid, base: Submap, level: int) -> SubmapGrid | None:
    """``full`` (a full grid compressed at ``level``) as a delta against ``base``, an earlier
    revision of the same submap; None when it cannot be one (another submap, not older, grids
    that do not line up). The ``tag`` is left for :func:`protocol.envelope.encode_delta`."""
    if full.is_delta or base.id != full.id or base.revision >= full.revision:
        return None
    dicts = dictionaries(base, full)
    if dicts is None:
        return None
    occ_dict, ver_dict = dicts
    if full.packing != "raw":  # trinary2, or trinary-ctx: its delta carries trinary2 content
        occ_raw = pack_trinary(full.occupancy_array())
        if occ_raw is None:  # cannot happen for a trinary2 grid; be safe, send it full
            return None
    else:
        occ_raw = full.occupancy_array().tobytes()
    occupancy = compress_bytes(occ_raw, level, occ_dict)
    vertical = compress_bytes(full.vertical_array().tobytes(), level, ver_dict)
    ref = GridBase(revision=base.revision, hash=base_hash(occ_dict, ver_dict), level=level)
    fields = full.model_dump(exclude={"base", "occupancy", "vertical"})
    return SubmapGrid(**fields, occupancy=occupancy, vertical=vertical, base=ref)


def resolve(delta: SubmapGrid, base: Submap | None) -> SubmapGrid:
    """The full grid ``delta`` stands for, compressed as the sender compressed it (so its
    envelope rebuilds bit for bit); raises :class:`DeltaError`.

    ``base``: what the receiver holds of that submap (None: nothing)."""
    ref = delta.base
    if ref is None:
        return delta
    where = f"grid {delta.robot}/{delta.seq} revision {delta.revision}"
    if base is None or base.id != delta.id:
        raise DeltaError("delta-base", f"{where}: delta against revision {ref.revision}, "
                         "which this agent does not hold")
    if base.revision != ref.revision:
        raise DeltaError("delta-base", f"{where}: delta against revision {ref.revision}, "
                         f"this agent holds revision {base.revision}")
    dicts = dictionaries(base, delta)
    if dicts is None or base_hash(*dicts) != ref.hash:
        raise DeltaError("delta-base", f"{where}: the held revision {ref.revision} differs "
                         "from the one the delta was made against (hash mismatch)")
    occ_dict, ver_dict = dicts
    n = delta.width * delta.height
    try:
        occ_raw = _decompress_channel(delta.occupancy, delta.occupancy_bytes, "occupancy",
                                      occ_dict)
        vertical = _decompress_channel(delta.vertical, n, "vertical", ver_dict)
    except GridError as exc:
        raise DeltaError("grid", f"{where}: {exc}") from None
    # the sender's full frames, rebuilt: same bytes, same level, same zstd parameters
    if delta.packing == "trinary-ctx":
        try:  # a cell code 3 in the delta's content is refused here
            occ_frame = trinary_ctx.recompress(occ_raw.tobytes(), delta.height, delta.width,
                                               ref.level)
        except GridError as exc:
            raise DeltaError("grid", f"{where}: {exc}") from None
    else:
        occ_frame = compress_bytes(occ_raw.tobytes(), ref.level)
    fields = delta.model_dump(exclude={"base", "occupancy", "vertical"})
    try:  # validating the rebuilt grid also refuses a trinary cell code 3
        return SubmapGrid(**fields, occupancy=occ_frame,
                          vertical=compress_channel(vertical, ref.level))
    except ValidationError as exc:
        raise DeltaError("grid", f"{where}: rebuilt grid is invalid: {exc}") from None


__all__ = ["DeltaError", "recut", "dictionaries", "base_hash", "make_delta", "resolve"]
