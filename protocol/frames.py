"""Frames: several envelopes of one sender in one Zenoh put, under one Ed25519 signature.

Why: a robot sends many small envelopes (poses of ~130 bytes, lockdowns of ~150); a 64-byte
signature on each is 10 % of a demo robot's bytes and a third of the GCS's. A frame carries
the envelopes one sender published within ``frame_linger_s`` (``agent.transport.outbox``)
and signs them once; each envelope stays individually authenticated and authorised.

Wire (msgpack array, on key ``magicmap/<fleet>/frames/<sender>``)::

    [1, "<sender>", <sig 64 | nil>, [["<key after the fleet prefix>", <envelope>], ...]]

The envelopes are sent without their own signature (``h``). The frame's signature is the
sender's Ed25519 signature over :func:`frame_signing_bytes` (``"magicmap-frame-ed25519\\0"``,
the sender, ``\\0``, then for each envelope in order the 16-byte :func:`entry_digest`:
SHA-256 of ``"magicmap-frame-entry\\0"`` and the envelope's ``signing_bytes``, truncated).
Without a signature (an insecure fleet) the envelopes go as they are.

Compressed (``seal(..., compress=True)``): the same msgpack as one zstd frame (with its
content size), sent only where it is smaller. A burst of lockdowns or poses repeats the key
prefix, the head's field names and the sender in every entry: 32 lockdowns take ~45 bytes
each instead of ~128 (docs/transport.md, "Frames"). A receiver tells the two apart by the
zstd magic number (msgpack's array never starts with it) and checks the declared size
against ``MAX_ENVELOPE_BYTES`` before it decompresses anything.

A receiver does not need the frame to check an envelope: :func:`open_frame` gives each
envelope back with a *frame proof* ``p = [sig, digests, index]`` in place of ``h``. That
envelope is self-contained (it is what stores hold and resync replies carry):
``protocol.envelope.decode`` recomputes its digest, finds it at ``index``, and has the
verifier check ``sig`` over the digests under the sender's key; a verifier that remembers a
verified frame pays one Ed25519 verify per frame, not per envelope.

Bounds: at most :data:`MAX_FRAME_ENTRIES` envelopes and ``MAX_ENVELOPE_BYTES`` in all; a frame
that breaks any rule raises :class:`~protocol.errors.DecodeError` (reason ``frame``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import msgpack
import zstandard

from protocol import keys
from protocol.channels import decompress_bounded
from protocol.envelope import (
    DIGEST_BYTES,
    MAX_ENVELOPE_BYTES,
    SIG_BYTES,
    entry_digest,
    frame_signing_bytes,
    signing_bytes,
)
from protocol.errors import DecodeError

FRAME_FORMAT = 1
MAX_FRAME_ENTRIES = 32
FRAME_ZSTD_LEVEL = 3
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def frame_key(fleet: str, sender: str) -> str:
    return f"magicmap/{fleet}/frames/{sender}"


def _head_and_body(outer: dict) -> tuple[list[Any], bytes]:
    return [outer[c] for c in "vksnt"], outer["b"]


def seal(sender: str, prefix: str, entries: Sequence[tuple[str, bytes]],
         signer: Callable[[bytes], bytes] | None, compress: bool = False) -> bytes:
    """The frame of ``entries`` (``(key, envelope)``, every key under ``prefix``, every
    envelope from ``sender`` and, with ``signer``, signed by it: its ``h`` is dropped and the
    frame signed instead); with ``compress``, zstd-compressed where that is smaller. Raises
    ValueError on an entry that does not belong in it."""
    if not 0 < len(entries) <= MAX_FRAME_ENTRIES:
        raise ValueError(f"a frame holds 1 to {MAX_FRAME_ENTRIES} envelopes, not {len(entries)}")
    out, digests = [], []
    for key, data in entries:
        if not key.startswith(prefix):
            raise ValueError(f"{key!r} is not under {prefix!r}")
        if signer is None:
            out.append([key[len(prefix):], data])
            continue
        outer = msgpack.unpackb(data, raw=False, use_list=False)
        if outer.get("s") != sender or not isinstance(outer.get("h"), bytes) or len(
                outer["h"]) != SIG_BYTES:
            raise ValueError(f"{key!r}: not an envelope signed by {sender!r}")
        del outer["h"]
        digests.append(entry_digest(signing_bytes(*_head_and_body(outer))))
        out.append([key[len(prefix):], msgpack.packb(outer, use_bin_type=True)])
    sig = None if signer is None else signer(frame_signing_bytes(sender, b"".join(digests)))
    data = msgpack.packb([FRAME_FORMAT, sender, sig, out], use_bin_type=True)
    if len(data) > MAX_ENVELOPE_BYTES:
        raise ValueError(f"frame of {len(data)} bytes, over {MAX_ENVELOPE_BYTES}")
    if compress:
        packed = zstandard.ZstdCompressor(level=FRAME_ZSTD_LEVEL,
                                          write_content_size=True).compress(data)
        if len(packed) < len(data):
            return packed
    return data


def _inflate(data: bytes, key_expr: str | None) -> bytes:
    """A compressed frame's msgpack, at most ``MAX_ENVELOPE_BYTES`` (bounded before anything
    is decompressed: :func:`protocol.channels.decompress_bounded`)."""
    try:
        return decompress_bounded(data, MAX_ENVELOPE_BYTES)
    except ValueError as exc:
        raise _bad(f"compressed frame: {exc}"[:300], key_expr) from None


def _bad(what: str, key_expr: str | None) -> DecodeError:
    return DecodeError("frame", what, key_expr)


def open_frame(data: bytes, prefix: str, key_expr: str | None = None
               ) -> tuple[str, list[tuple[str, bytes]]]:
    """``(sender, [(key, envelope)])`` of a frame; a signed frame's envelopes carry their frame
    proof (``p``). Checks only the frame's shape, never a signature (the envelope decoder does,
    per envelope). Raises :class:`DecodeError` (``frame``)."""
    if not isinstance(data, bytes) or not 0 < len(data) <= MAX_ENVELOPE_BYTES:
        raise _bad("a frame is 1 byte to 16 MiB", key_expr)
    if data.startswith(_ZSTD_MAGIC):
        data = _inflate(data, key_expr)
    try:
        frame = msgpack.unpackb(data, raw=False, use_list=False, strict_map_key=True,
                                max_array_len=MAX_FRAME_ENTRIES + 4)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types; all mean "not msgpack"
        raise _bad(f"not msgpack: {type(exc).__name__}", key_expr) from None
    if not (isinstance(frame, tuple) and len(frame) == 4 and frame[0] == FRAME_FORMAT):
        raise _bad(f"not a format-{FRAME_FORMAT} frame", key_expr)
    _, sender, sig, entries = frame
    if not isinstance(sender, str) or not isinstance(entries, tuple) or not (
            0 < len(entries) <= MAX_FRAME_ENTRIES):
        raise _bad(f"a frame names its sender and holds 1 to {MAX_FRAME_ENTRIES} envelopes",
                   key_expr)
    if sig is not None and not (isinstance(sig, bytes) and len(sig) == SIG_BYTES):
        raise _bad(f"a frame's signature is {SIG_BYTES} bytes", key_expr)
    try:
        keys.check_name(sender, "sender")
    except keys.InvalidKey as exc:
        raise _bad(str(exc), key_expr) from None
    items, outers = [], []
    for e in entries:
        if not (isinstance(e, tuple) and len(e) == 2 and isinstance(e[0], str)
                and isinstance(e[1], bytes) and e[1]):
            raise _bad("a frame entry is [key, envelope bytes]", key_expr)
        items.append((prefix + e[0], e[1]))
    if sig is None:
        return sender, items
    digests = []
    for key, env in items:
        try:
            outer = msgpack.unpackb(env, raw=False, use_list=False, strict_map_key=True)
            if not isinstance(outer, dict) or "h" in outer or "p" in outer:
                raise ValueError("an envelope in a signed frame carries no signature of its own")
            head, body = _head_and_body(outer)
            if not isinstance(body, bytes):
                raise ValueError("b is not bytes")
            digests.append(entry_digest(signing_bytes(head, body)))
        except Exception as exc:  # noqa: BLE001 - malformed entry: the whole frame is refused
            raise _bad(f"{key[:200]}: {type(exc).__name__}: {exc}"[:300], key_expr) from None
        outers.append(outer)
    joined = b"".join(digests)
    out = []
    for i, ((key, _), outer) in enumerate(zip(items, outers, strict=True)):
        outer = dict(outer)
        outer["p"] = [sig, joined, i]
        out.append((key, msgpack.packb(outer, use_bin_type=True)))
    return sender, out


__all__ = ["DIGEST_BYTES", "FRAME_FORMAT", "FRAME_ZSTD_LEVEL", "MAX_FRAME_ENTRIES",
           "entry_digest", "frame_key", "frame_signing_bytes", "open_frame", "seal"]
