"""What an agent holds, for resync: the ``Digest`` body and its hashes (docs/protocol.md,
"Digest"). Full (listed or packed), compact (count and hash) or a bucket summary.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Annotated, ClassVar

import msgpack
import zstandard
from pydantic import Field, PrivateAttr, model_validator

from protocol import keys
from protocol.channels import decompress_bounded
from protocol.messages import MAX_DIGEST_ENTRIES, Message, Name, Revision, Stamp


def digest_hash(entries: Mapping[str, int]) -> str:
    """SHA-256 (hex) over ``"<key> <revision>\\n"`` lines in key order: two agents holding the
    same items at the same revisions get the same hash, whatever order they stored them in."""
    h = hashlib.sha256()
    for key in sorted(entries):
        h.update(f"{key} {entries[key]}\n".encode())
    return h.hexdigest()


#: most bytes a packed digest may take on the wire, and unpack to (about 80 bytes per entry)
MAX_PACKED_DIGEST_BYTES = 4 * 1024 * 1024
_MAX_UNPACKED_DIGEST_BYTES = 80 * MAX_DIGEST_ENTRIES


def _unpack_entries(data: bytes, prefix: str, count: int) -> dict[str, int]:
    """A packed digest's map (see :meth:`Digest.packed_of`), every key checked; ValueError
    (and so a rejected body) for anything else. The declared size is bounded before the
    decompressor allocates it."""
    try:
        raw = decompress_bounded(data, _MAX_UNPACKED_DIGEST_BYTES)
        rel = msgpack.unpackb(raw, raw=False, strict_map_key=True,
                              max_map_len=MAX_DIGEST_ENTRIES)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError,
            TypeError) as exc:
        raise ValueError(f"packed entries do not unpack: {exc}") from None
    if not isinstance(rel, dict) or len(rel) != count:
        raise ValueError(f"packed entries: expected a map of {count} entries")
    out: dict[str, int] = {}
    for rk, rev in rel.items():
        if not isinstance(rk, str) or type(rev) is not int or not 0 <= rev < 2**63:
            raise ValueError("packed entries: each must be a key and a revision")
        key = prefix + rk
        keys.check_key(key)
        out[key] = rev
    return out


def bucket_hash(entries: Mapping[str, int]) -> str:
    """The short (64-bit, hex) form of :func:`digest_hash` a bucket summary carries: enough to
    see that two agents' copies of one bucket differ, at a quarter of the bytes."""
    return digest_hash(entries)[:16]


class Digest(Message):
    """What an agent holds, for resync: the full ``key -> revision`` map, or (compact form,
    ``entries`` None) just the count and hash, which is enough to see that nothing differs.

    ``buckets`` (optional, compact form only): per resync bucket (a key prefix relative to
    ``prefix``, e.g. ``robots/r1/``), its ``(count, bucket_hash)``. One reply then tells an
    asker which buckets differ, instead of one compact query per bucket (a fleet of N robots
    has 2N + 1 buckets); agents that do not know the field ignore it."""

    KIND: ClassVar[str] = "digest"

    agent: Name
    stamp: Stamp
    prefix: Annotated[str, Field(max_length=keys.MAX_KEY_LEN)] = ""
    count: Annotated[int, Field(ge=0, le=MAX_DIGEST_ENTRIES)]
    hash: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    entries: Annotated[dict[str, Revision], Field(max_length=MAX_DIGEST_ENTRIES)] | None = None
    packed: Annotated[bytes, Field(max_length=MAX_PACKED_DIGEST_BYTES)] | None = None
    buckets: Annotated[
        dict[Annotated[str, Field(max_length=keys.MAX_KEY_LEN)],
             tuple[Annotated[int, Field(ge=0, le=MAX_DIGEST_ENTRIES)],
                   Annotated[str, Field(pattern=r"^[0-9a-f]{16}$")]]],
        Field(max_length=MAX_DIGEST_ENTRIES),
    ] | None = None

    _unpacked: dict[str, int] | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _consistent(self) -> Digest:
        if self.buckets is not None:
            if self.entries is not None or self.packed is not None:
                raise ValueError("a bucket summary comes with the compact form only")
            if sum(c for c, _ in self.buckets.values()) != self.count:
                raise ValueError("bucket counts do not add up to the digest's count")
        if self.packed is not None:
            if self.entries is not None:
                raise ValueError("entries are either listed or packed, not both")
            entries = _unpack_entries(self.packed, self.prefix, self.count)
            if digest_hash(entries) != self.hash:
                raise ValueError("hash does not match the packed entries")
            self._unpacked = entries
            return self
        if self.entries is None:
            return self
        if len(self.entries) != self.count:
            raise ValueError(f"count {self.count} but {len(self.entries)} entries")
        for key in self.entries:
            keys.check_key(key)
            if not key.startswith(self.prefix):
                raise ValueError(f"entry {key!r} is outside prefix {self.prefix!r}")
        if digest_hash(self.entries) != self.hash:
            raise ValueError("hash does not match the entries")
        return self

    @classmethod
    def of(cls, agent: str, stamp: float, entries: Mapping[str, int], prefix: str = "",
           compact: bool = False) -> Digest:
        """The digest of ``entries`` (full, or compact without them)."""
        entries = dict(entries)
        return cls(agent=agent, stamp=stamp, prefix=prefix, count=len(entries),
                   hash=digest_hash(entries), entries=None if compact else entries)

    def compact(self) -> Digest:
        out = self.model_copy(update={"entries": None, "packed": None})
        out._unpacked = None
        return out

    def all_entries(self) -> dict[str, int] | None:
        """The ``key -> revision`` map, listed or packed; None for the compact form."""
        if self.entries is not None:
            return dict(self.entries)
        return None if self._unpacked is None else dict(self._unpacked)

    @classmethod
    def packed_of(cls, agent: str, stamp: float, entries: Mapping[str, int],
                  prefix: str = "") -> Digest:
        """The full digest of ``entries`` with the map packed: keys relative to ``prefix``,
        msgpack, zstd: every key of a bucket repeats the fleet and robot prefix, which packing
        all but removes (docs/BENCHMARKS.md, "choices")."""
        entries = dict(entries)
        for key in entries:
            if not key.startswith(prefix):
                raise ValueError(f"entry {key!r} is outside prefix {prefix!r}")
        rel = {k[len(prefix):]: r for k, r in sorted(entries.items())}
        data = zstandard.ZstdCompressor(level=9, write_content_size=True).compress(
            msgpack.packb(rel, use_bin_type=True))
        return cls(agent=agent, stamp=stamp, prefix=prefix, count=len(entries),
                   hash=digest_hash(entries), packed=data)

    @classmethod
    def summary(cls, agent: str, stamp: float, buckets: Mapping[str, Mapping[str, int]],
                prefix: str = "") -> Digest:
        """The compact digest of every entry in ``buckets`` (relative bucket prefix -> its
        ``key -> revision``), with each bucket's count and short hash."""
        entries = {k: r for b in buckets.values() for k, r in b.items()}
        return cls(agent=agent, stamp=stamp, prefix=prefix, count=len(entries),
                   hash=digest_hash(entries),
                   buckets={b: (len(e), bucket_hash(e)) for b, e in buckets.items() if e})
