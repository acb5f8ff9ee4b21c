"""The small attachment every magicmap put, query and reply carries.

Why: fault rules are per link (sender -> receiver), so a receiver must know the sender without
decoding the payload (which the transport never does), and per-class receive counters need the
class. The attachment also lists the agents the *sender's* fault rules say must not get this
message, so a rule holds even when only the sender has the fault file (one Zenoh put reaches
everyone; the excluded receivers discard it). Format, ASCII::

    m1;<sender>;<class or empty>;<seq>;<excluded,agents,or empty>

Anything else (a plain ``z_put`` from a tool) parses as an unknown sender.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import zenoh

from agent.transport.budget import MessageClass
from protocol import keys

UNKNOWN_SENDER = "?"
_MAGIC = "m1"


class Attachment(NamedTuple):
    sender: str
    cls: MessageClass | None
    seq: int
    excluded: frozenset[str] = frozenset()


def encode_attachment(
    sender: str, cls: MessageClass | None, seq: int, excluded: frozenset[str] | set[str] = ()
) -> bytes:
    c = "" if cls is None else str(int(cls))
    return f"{_MAGIC};{sender};{c};{seq};{','.join(sorted(excluded))}".encode()


def decode_attachment(raw: bytes | None) -> Attachment:
    """Parse an attachment; never raises (a foreign or garbled one gives an unknown sender)."""
    if not raw:
        return Attachment(UNKNOWN_SENDER, None, -1)
    try:
        magic, sender, c, seq, excl = raw.decode("ascii").split(";")
        if magic != _MAGIC or not sender:
            raise ValueError
        cls = MessageClass(int(c)) if c else None
        excluded = frozenset(excl.split(",")) if excl else frozenset()
        return Attachment(sender, cls, int(seq), excluded)
    except (ValueError, UnicodeDecodeError):
        return Attachment(UNKNOWN_SENDER, None, -1)


def key_kind(key: str) -> str:
    """What a key names, for the per-kind counters (``other`` for keys outside the key-space,
    e.g. a wildcard selector)."""
    try:
        return keys.parse(key).kind.value
    except Exception:
        parts = key.split("/")
        return parts[2] if len(parts) > 2 else "other"


def direct(fn: Callable) -> zenoh.handlers.Callback:
    """Run ``fn`` on Zenoh's own thread (our callbacks are constant-time hand-offs).

    The default "indirect" callbacks get a Python thread of their own, which keeps the
    interpreter from exiting while a session is open; direct ones do not.
    """
    return zenoh.handlers.Callback(fn, indirect=False)


def bytes_or_none(z: zenoh.ZBytes | None) -> bytes | None:
    return z.to_bytes() if z is not None else None
