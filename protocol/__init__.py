"""The wire contract of a magicmap fleet, and nothing else (no I/O, no Zenoh).

- :mod:`protocol.keys`: the key-space, its builders, the parser, subscription patterns.
- :mod:`protocol.messages`: pydantic models of the bodies (SubmapMeta, SubmapGrid, Constraint,
  RobotPose, Lockdown); :mod:`protocol.digest`: the resync ``Digest``; :mod:`protocol.channels`:
  a grid channel's zstd frame; :mod:`protocol.submap`: the in-memory submap (a wire type).
- :mod:`protocol.envelope`: msgpack envelope with version, kind, sender, seq, stamp, optional
  fleet HMAC; ``decode`` raises only :class:`DecodeError`; :class:`ReplayGuard`.
- :mod:`protocol.registry`: the one table of message kinds (model, key, resync, apply step).
- :mod:`protocol.errors`: :class:`DecodeError` and its reason codes.

User documentation: ``docs/protocol.md``.
"""

from protocol import keys
from protocol.digest import Digest
from protocol.envelope import (
    PROTOCOL_VERSION,
    Envelope,
    ReplayGuard,
    check_key_agrees,
    decode,
    encode,
    key_for,
)
from protocol.errors import REASONS, DecodeError
from protocol.messages import (
    Constraint,
    ConstraintSwitch,
    Lockdown,
    Message,
    RobotPose,
    SubmapGrid,
    SubmapMeta,
    constraint_id,
)
from protocol.registry import MODELS

__all__ = [
    "keys", "PROTOCOL_VERSION", "Envelope", "ReplayGuard", "check_key_agrees", "decode",
    "encode", "key_for", "REASONS", "DecodeError", "MODELS", "Constraint", "ConstraintSwitch",
    "Digest", "Lockdown",
    "Message", "RobotPose", "SubmapGrid", "SubmapMeta", "constraint_id",
]
