"""The envelope every payload travels in: msgpack, optionally signed with the fleet key.

Wire layout (one msgpack map; short keys because every grid re-send pays for them)::

    {"v": 1,            protocol version (int)
     "k": "submap_grid", body kind (a key of protocol.registry.MODELS)
     "s": "r1",         sender agent name
     "n": 42,           sender's sequence number (int, 0 .. 2**63-1, increasing per sender)
     "t": 1234.5,       sender's stamp (float seconds)
     "b": <bin>,        the body: msgpack of the model's fields
     "h": <bin 64>}     the sender's Ed25519 signature (or, in a legacy fleet-key fleet, a
                        32-byte HMAC-SHA256 tag)
     or "p": [<bin 64>, <bin 16 x m>, i]: a frame proof instead of "h" (protocol.frames):
                        the sender's signature over the digests of the m envelopes it sent
                        in one frame, this one's at index i

The body is nested as bytes so that the tag covers exactly the bytes that were sent, and so a
forged envelope is rejected before its body is even parsed. The signature is Ed25519 over
:func:`signing_bytes` (``"magicmap-envelope-ed25519\\0" + msgpack([v, k, s, n, t, b])``), made by
the sender's key and checked by the receiver's ``verifier`` against the fleet roster
(``agent.security.signing``); the legacy tag is
``HMAC-SHA256(fleet_key, "magicmap-envelope\\0" + msgpack([v, k, s, n, t, b]))``.

:func:`decode` accepts any byte string and either returns an :class:`Envelope` whose body passed
its model's strict validation (and agrees with the key it arrived on) or raises
:class:`~protocol.errors.DecodeError`; nothing else escapes it.
"""

from __future__ import annotations

import hmac
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from hashlib import sha256
from typing import Any

import msgpack
from pydantic import ValidationError

from protocol import keys, registry
from protocol.channels import GridError
from protocol.errors import DecodeError
from protocol.messages import MAX_STAMP, GridBase, Message, RobotPose, SubmapGrid
from protocol.registry import MODELS, key_for

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = frozenset({PROTOCOL_VERSION})
MAX_ENVELOPE_BYTES = 16 * 1024 * 1024
MAX_ENVELOPE_SEQ = 2**63 - 1
TAG_BYTES = 32
SIG_BYTES = 64
_TAG_DOMAIN = b"magicmap-envelope\0"
_SIG_DOMAIN = b"magicmap-envelope-ed25519\0"
_FRAME_DOMAIN = b"magicmap-frame-ed25519\0"
_ENTRY_DOMAIN = b"magicmap-frame-entry\0"
DIGEST_BYTES = 16
MAX_PROOF_ENTRIES = 32

#: ``signer(signing_bytes) -> 64-byte signature``
Signer = Callable[[bytes], bytes]
#: ``verifier(sender, kind, signing_bytes, signature or None, key_expr)``: returns if the
#: envelope is authentic, raises :class:`DecodeError` if not (``agent.security.signing``)
Verifier = Callable[[str, str, bytes, "bytes | None", "str | None"], None]
_REQUIRED = frozenset("vksntb")
_ALLOWED = _REQUIRED | {"h", "p"}


@dataclass(frozen=True, slots=True)
class Envelope:
    """A decoded payload: who sent it, when, in which order, and the validated body."""

    version: int
    kind: str
    sender: str
    seq: int
    stamp: float
    body: Message
    signed: bool = False  # True only when the tag was verified against a fleet key
    key_expr: str | None = None
    parsed: keys.ParsedKey | None = None  # key_expr parsed (decode checked the body agrees)

    @property
    def revision(self) -> int:
        """What the store orders versions by: the body's revision, else the envelope seq
        (robot poses, whose newest is simply the latest sent)."""
        hint = self.body.revision_hint
        return self.seq if hint is None else hint


# --- encoding ---------------------------------------------------------------------------------


def _tag(fleet_key: bytes, head: list[Any], body: bytes) -> bytes:
    signed = _TAG_DOMAIN + msgpack.packb([*head, body], use_bin_type=True)
    return hmac.new(fleet_key, signed, sha256).digest()


def signing_bytes(head: list[Any], body: bytes) -> bytes:
    """What an Ed25519 signature covers: a domain tag and the msgpack of head and body bytes."""
    return _SIG_DOMAIN + msgpack.packb([*head, body], use_bin_type=True)


def entry_digest(signed: bytes) -> bytes:
    """An envelope's digest in a frame (``protocol.frames``), from its :func:`signing_bytes`."""
    return sha256(_ENTRY_DOMAIN + signed).digest()[:DIGEST_BYTES]


def frame_signing_bytes(sender: str, digests: bytes) -> bytes:
    """What a frame's signature covers: domain, sender, and its envelopes' digests in order."""
    return _FRAME_DOMAIN + sender.encode() + b"\0" + digests


def _check_fleet_key(key: object) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) < 16:
        raise ValueError("the fleet key must be at least 16 bytes")
    return bytes(key)


def encode(msg: Message, sender: str, seq: int, stamp: float, key: bytes | None = None,
           signer: Signer | None = None) -> bytes:
    """The wire bytes of ``msg`` from ``sender``; signed by ``signer`` (the sender's Ed25519
    key, ``agent.security.signing.Signer``) or, legacy, tagged with a fleet ``key``.

    ``seq`` must increase per sender (take it from ``Store.next_seq``) so that receivers'
    :class:`ReplayGuard` accepts it. Raises ``ValueError`` on a bad argument.
    """
    if not isinstance(msg, Message) or MODELS.get(msg.KIND) is not type(msg):
        raise ValueError(f"cannot encode {type(msg).__name__}: not a protocol message model")
    keys.check_name(sender, "sender")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= MAX_ENVELOPE_SEQ:
        raise ValueError(f"envelope seq must be an int in [0, 2**63-1], got {seq!r}")
    stamp = float(stamp)
    if not (math.isfinite(stamp) and abs(stamp) <= MAX_STAMP):
        raise ValueError(f"envelope stamp must be finite and within +-{MAX_STAMP:g}, got {stamp}")
    head = [PROTOCOL_VERSION, msg.KIND, sender, seq, stamp]
    return _sealed(head, _body_bytes(msg, head), key, signer)


def _sealed(head: list[Any], body: bytes, key: bytes | None, signer: Signer | None) -> bytes:
    if signer is not None:
        sig = signer(signing_bytes(head, body))
        if not isinstance(sig, bytes) or len(sig) != SIG_BYTES:
            raise ValueError(f"a signer must return {SIG_BYTES} bytes")
        return _pack(head, body, None, sig)
    return _pack(head, body, None if key is None else _check_fleet_key(key))


def _body_bytes(msg: Message, head: list[Any]) -> bytes:
    """The body's msgpack: every field except those a decoder can fill in, so they cost
    nothing: fields at their default (older decoders fill these in too), a ``stamp`` equal to
    the envelope's ``t``, and a robot pose's ``robot`` equal to the sender (see
    :func:`_fill_implied`)."""
    body = msg.model_dump(mode="python", exclude_defaults=True)
    if body.get("stamp") == head[4]:
        del body["stamp"]
    if isinstance(msg, RobotPose) and body.get("robot") == head[2]:
        del body["robot"]
    return msgpack.packb(body, use_bin_type=True)


def _fill_implied(model: type[Message], raw_body: dict[Any, Any], head: list[Any]) -> None:
    """Put back what :func:`_body_bytes` left out because the head carries it: the envelope's
    stamp for a missing ``stamp``, the sender for a robot pose's missing ``robot``. (A robot
    publishes its own pose; the key agreement check still compares the key's robot.)"""
    if "stamp" in model.model_fields and "stamp" not in raw_body:
        raw_body["stamp"] = float(head[4])
    if model is RobotPose and "robot" not in raw_body:
        raw_body["robot"] = head[2]


def _pack(head: list[Any], body: bytes, key: bytes | None, tag: bytes | None = None) -> bytes:
    out: dict[str, Any] = dict(zip("vksnt", head, strict=True))
    out["b"] = body
    if key is not None:
        tag = _tag(key, head, body)
    if tag is not None:
        out["h"] = tag
    data = msgpack.packb(out, use_bin_type=True)
    if len(data) > MAX_ENVELOPE_BYTES:
        raise ValueError(f"encoded envelope is {len(data)} bytes, over {MAX_ENVELOPE_BYTES}")
    return data


# --- delta grids --------------------------------------------------------------------------------


def encode_delta(full_data: bytes, delta: SubmapGrid, key: bytes | None = None,
                 signer: Signer | None = None) -> bytes:
    """The live form of a grid whose full envelope is ``full_data`` (what the sender stored):
    ``delta`` (from :func:`protocol.grid_delta.make_delta`) in an envelope with the same head
    (sender, seq, stamp), carrying the full envelope's tag in ``delta.base.tag``, so a receiver
    can rebuild and verify the full envelope (:func:`rebuild_full`). Signed with ``key`` like
    any envelope. Raises ``ValueError`` when the two do not belong together."""
    outer = msgpack.unpackb(full_data, raw=False, use_list=True, strict_map_key=True)
    head = [outer[c] for c in "vksnt"]
    if head[1] != SubmapGrid.KIND or delta.base is None:
        raise ValueError("encode_delta needs a full submap_grid envelope and a delta grid")
    full = msgpack.unpackb(outer["b"], raw=False, use_list=False)
    if (full.get("robot"), full.get("seq"), full.get("revision")) != (
            delta.robot, delta.seq, delta.revision):
        raise ValueError(f"delta of grid {delta.robot}/{delta.seq} revision {delta.revision} "
                         "does not match the full envelope")
    ref = GridBase(**{**delta.base.model_dump(), "tag": outer.get("h")})
    body = SubmapGrid(**{**delta.model_dump(exclude={"base"}), "base": ref})
    return _sealed(head, _body_bytes(body, head), key, signer)


def rebuild_full(delta_env: Envelope, full: SubmapGrid) -> bytes:
    """The full envelope a delta stood for: ``full`` (from :func:`protocol.grid_delta.resolve`)
    under the delta's head, with the sender's tag over it. Decode the result with the fleet
    key to check it is exactly what the sender signed (a receiver whose zstd build compresses
    differently gets a ``signature`` error, and resync brings the full grid)."""
    body = delta_env.body
    if not isinstance(body, SubmapGrid) or body.base is None or full.base is not None:
        raise ValueError("rebuild_full needs a delta grid envelope and its resolved full grid")
    head = [delta_env.version, delta_env.kind, delta_env.sender, delta_env.seq, delta_env.stamp]
    return _pack(head, _body_bytes(full, head), None, body.base.tag)


# --- decoding ---------------------------------------------------------------------------------


def _unpack(data: bytes, what: str, key_expr: str | None) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types; all mean "not msgpack"
        raise DecodeError("msgpack", f"{what}: {type(exc).__name__}: {exc}"[:300],
                          key_expr) from None


def _schema_reason(exc: ValidationError) -> str:
    for err in exc.errors():
        if isinstance(err.get("ctx", {}).get("error"), GridError):
            return "grid"
    return "schema"


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(p) for p in err["loc"]) or "body"
        parts.append(f"{loc}: {err['msg']}")
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_head(outer: object, key_expr: str | None) -> None:
    if not isinstance(outer, dict):
        raise DecodeError("envelope", f"expected a map, got {type(outer).__name__}", key_expr)
    if "v" in outer and _is_int(outer["v"]) and outer["v"] not in SUPPORTED_VERSIONS:
        raise DecodeError("version", f"protocol version {outer['v']} is not supported "
                          f"(this build speaks {sorted(SUPPORTED_VERSIONS)})", key_expr)
    fields = set(outer)
    if not (_REQUIRED <= fields <= _ALLOWED):
        missing, extra = sorted(_REQUIRED - fields), sorted(map(str, fields - _ALLOWED))
        raise DecodeError("envelope", f"fields missing {missing}, unexpected {extra[:5]}",
                          key_expr)
    v, k, s, n, t, b = (outer[c] for c in "vksntb")
    problems = []
    if not _is_int(v):
        problems.append("v is not an int")
    if not isinstance(k, str):
        problems.append("k is not a string")
    if not isinstance(s, str):
        problems.append("s is not a string")
    if not (_is_int(n) and 0 <= n <= MAX_ENVELOPE_SEQ):
        problems.append("n is not an int in [0, 2**63-1]")
    if not (isinstance(t, float | int) and not isinstance(t, bool)
            and math.isfinite(t) and abs(t) <= MAX_STAMP):
        problems.append("t is not a finite stamp")
    if not isinstance(b, bytes):
        problems.append("b is not bytes")
    if "h" in outer and not (isinstance(outer["h"], bytes)
                             and len(outer["h"]) in (TAG_BYTES, SIG_BYTES)):
        problems.append(f"h is not {SIG_BYTES} (or {TAG_BYTES}) bytes")
    if "p" in outer:
        p = outer["p"]
        if "h" in outer:
            problems.append("both h and p")
        elif not (isinstance(p, tuple) and len(p) == 3 and isinstance(p[0], bytes)
                  and len(p[0]) == SIG_BYTES and isinstance(p[1], bytes)
                  and 0 < len(p[1]) <= MAX_PROOF_ENTRIES * DIGEST_BYTES
                  and len(p[1]) % DIGEST_BYTES == 0 and _is_int(p[2])
                  and 0 <= p[2] < len(p[1]) // DIGEST_BYTES):
            problems.append(f"p is not [signature, digests (up to {MAX_PROOF_ENTRIES}), index]")
    if problems:
        raise DecodeError("envelope", "; ".join(problems), key_expr)
    if k not in MODELS:
        raise DecodeError("kind", f"unknown body kind {k[:60]!r}", key_expr)
    try:
        keys.check_name(s, "sender")
    except keys.InvalidKey as exc:
        raise DecodeError("envelope", str(exc), key_expr) from None


def decode(data: object, key_expr: object = None, key: bytes | None = None,
           *, max_size: int = MAX_ENVELOPE_BYTES, verifier: Verifier | None = None) -> Envelope:
    """Decode and validate one envelope; raise only :class:`DecodeError`.

    ``key_expr``: the concrete key the payload arrived on (a ``str``, or a ``zenoh.KeyExpr``,
    which is read as its string); when given, the body must agree with it (kind, robot, seq,
    constraint id, agent). ``data`` may be ``bytes``, ``bytearray`` or ``memoryview`` (pass
    ``sample.payload.to_bytes()`` from Zenoh). ``key``: the fleet key; when given, the
    envelope must be signed with it. ``verifier``: checks the sender's signature (against
    the fleet roster) before the body is parsed; it raises the reject. Without either a tag,
    if present, is not checked and ``Envelope.signed`` is False.
    """
    fleet_key = None if key is None else _check_fleet_key(key)  # a config error: ValueError
    try:
        if key_expr is not None and not isinstance(key_expr, str):
            key_expr = str(key_expr)  # a zenoh.KeyExpr (sample.key_expr) prints as its key
        return _decode(data, key_expr, fleet_key, max_size, verifier)
    except DecodeError:
        raise
    except Exception as exc:  # noqa: BLE001 - the contract: nothing but DecodeError escapes
        where = key_expr if isinstance(key_expr, str) else None
        raise DecodeError("internal", f"{type(exc).__name__}: {exc}"[:300], where) from exc


def _decode(data: object, key_expr: str | None, key: bytes | None, max_size: int,
            verifier: Verifier | None = None) -> Envelope:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError("envelope", f"payload must be bytes, got {type(data).__name__}",
                          key_expr)
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if not 0 < size <= max_size:
        raise DecodeError("size", f"payload is {size} bytes (accepted: 1 to {max_size})",
                          key_expr)
    if not isinstance(data, bytes):
        data = data.tobytes() if isinstance(data, memoryview) else bytes(data)
    outer = _unpack(data, "envelope", key_expr)
    _check_head(outer, key_expr)
    head = [outer[c] for c in "vksnt"]
    body_bytes: bytes = outer["b"]
    signed = False
    if verifier is not None:
        tag, proof = outer.get("h"), outer.get("p")
        signed_bytes = signing_bytes(head, body_bytes)
        if proof is not None:  # signed as one of a frame: its digest must be where it says
            sig, digests, i = proof
            if digests[i * DIGEST_BYTES:(i + 1) * DIGEST_BYTES] != entry_digest(signed_bytes):
                raise DecodeError("signature", "the envelope is not the one its frame proof "
                                  "covers", key_expr)
            verifier(head[2], head[1], frame_signing_bytes(head[2], digests), sig, key_expr)
        else:
            verifier(head[2], head[1], signed_bytes,
                     tag if tag is not None and len(tag) == SIG_BYTES else None, key_expr)
        signed = True
    elif key is not None:
        if "h" not in outer:
            raise DecodeError("unsigned", "the fleet requires signed envelopes", key_expr)
        if len(outer["h"]) != TAG_BYTES or not hmac.compare_digest(
                outer["h"], _tag(key, head, body_bytes)):
            raise DecodeError("signature", "tag does not verify under the fleet key", key_expr)
        signed = True
    raw_body = _unpack(body_bytes, "body", key_expr)
    if not isinstance(raw_body, dict):
        raise DecodeError("schema", f"body is a {type(raw_body).__name__}, not a map", key_expr)
    model = MODELS[head[1]]
    _fill_implied(model, raw_body, head)
    try:
        body = model.model_validate(raw_body, strict=True)
    except ValidationError as exc:
        raise DecodeError(_schema_reason(exc), f"{model.__name__}: {_describe(exc)}",
                          key_expr) from None
    parsed = None if key_expr is None else check_key_agrees(key_expr, body)
    return Envelope(version=head[0], kind=head[1], sender=head[2], seq=head[3],
                    stamp=float(head[4]), body=body, signed=signed, key_expr=key_expr,
                    parsed=parsed)


# --- key agreement ----------------------------------------------------------------------------

def check_key_agrees(key_expr: str, body: Message) -> keys.ParsedKey:
    """``key_expr`` parsed; raise ``DecodeError("key-mismatch")`` unless ``body`` belongs
    under it."""
    try:
        parsed = keys.parse(key_expr)
    except keys.InvalidKey as exc:
        raise DecodeError("key-mismatch", str(exc), key_expr[:200]) from None
    expected = registry.BY_KIND[parsed.kind].model
    if expected is not type(body):
        raise DecodeError("key-mismatch", f"a {parsed.kind.value} key cannot carry a "
                          f"{type(body).__name__}", key_expr)
    problems = registry.disagreements(parsed, body)
    if problems:
        raise DecodeError("key-mismatch", "; ".join(problems), key_expr)
    return parsed


# --- replay protection ------------------------------------------------------------------------


class ReplayGuard:
    """Rejects envelopes whose (sender, seq) was already accepted or is too old.

    Senders number envelopes increasingly, but a sender's priority queue may send them out of
    order (a lockdown overtakes a queued grid), so a strict "greater than the last" rule would
    drop good messages. Like IPsec's anti-replay window, each sender keeps its highest seq and
    a bitmap of the ``window`` seqs below it: anything newer is accepted, anything inside the
    window is accepted once, anything older than the window is rejected.

    Use it on live subscriptions only: resync replies legitimately re-deliver old envelopes
    (the store's revisions make those idempotent). Memory is bounded by ``max_senders``; the
    least recently heard sender is forgotten first. Not thread-safe (asyncio thread only).
    """

    def __init__(self, window: int = 1024, max_senders: int = 4096) -> None:
        if window < 1 or max_senders < 1:
            raise ValueError("window and max_senders must be positive")
        self.window = window
        self.max_senders = max_senders
        self._mask = (1 << window) - 1
        self._state: OrderedDict[str, tuple[int, int]] = OrderedDict()  # sender -> (high, bits)

    def accept(self, sender: str, seq: int) -> bool:
        """Record ``(sender, seq)``; False (and nothing recorded) when it is a replay."""
        state = self._state.get(sender)
        if state is None:
            self._state[sender] = (seq, 1)
            if len(self._state) > self.max_senders:
                self._state.popitem(last=False)
            return True
        high, bits = state
        self._state.move_to_end(sender)
        if seq > high:
            shift = seq - high
            bits = ((bits << shift) | 1) & self._mask if shift < self.window else 1
            self._state[sender] = (seq, bits)
            return True
        age = high - seq
        if age >= self.window or bits >> age & 1:
            return False
        self._state[sender] = (high, bits | (1 << age))
        return True

    def check(self, env: Envelope) -> Envelope:
        """Return ``env`` if it is fresh, else raise ``DecodeError("replay")``."""
        if not self.accept(env.sender, env.seq):
            raise DecodeError("replay", f"seq {env.seq} from {env.sender!r} was already seen "
                              "or is older than the window", env.key_expr)
        return env

    def forget(self, sender: str) -> None:
        """Drop a sender's state (e.g. an operator confirmed it restarted with a fresh store)."""
        self._state.pop(sender, None)

    def highest(self, sender: str) -> int | None:
        state = self._state.get(sender)
        return None if state is None else state[0]


__all__ = [
    "PROTOCOL_VERSION", "SUPPORTED_VERSIONS", "MAX_ENVELOPE_BYTES", "SIG_BYTES", "Envelope",
    "Signer", "Verifier", "signing_bytes", "encode", "entry_digest", "frame_signing_bytes",
    "decode", "check_key_agrees", "key_for", "ReplayGuard", "encode_delta", "rebuild_full",
]
