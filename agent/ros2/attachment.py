"""rmw_zenoh's per-sample attachment: who sent a sample, its number and source time.

33 bytes, in zenoh-ext's serialisation: ``sequence_number`` (int64, little-endian, from 1),
``source_timestamp`` (int64 nanoseconds since the epoch), then ``source_gid`` as a sequence of
16 bytes (a length byte, 16, then the bytes). rmw_zenoh (``attachment_helpers.cpp``) writes it on
every published sample and subscribers read the GID and sequence number from it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

GID_SIZE = 16
SIZE = 8 + 8 + 1 + GID_SIZE


@dataclass(frozen=True, slots=True)
class Attachment:
    sequence_number: int
    source_timestamp: int
    source_gid: bytes

    def encode(self) -> bytes:
        if len(self.source_gid) != GID_SIZE:
            raise ValueError(f"source_gid must be {GID_SIZE} bytes, got {len(self.source_gid)}")
        return struct.pack("<qqB", self.sequence_number, self.source_timestamp,
                           GID_SIZE) + self.source_gid

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """Raises ValueError on anything but the 33-byte layout."""
        if len(data) != SIZE:
            raise ValueError(f"rmw_zenoh attachment must be {SIZE} bytes, got {len(data)}")
        seq, stamp, n = struct.unpack_from("<qqB", data)
        if n != GID_SIZE:
            raise ValueError(f"rmw_zenoh attachment GID length {n}, expected {GID_SIZE}")
        return cls(seq, stamp, bytes(data[17:]))
