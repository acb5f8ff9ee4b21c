"""Application-level fleet authentication: sign what we send, verify and de-duplicate what we get.

The fleet key (``fleet.key``, made by ``magicmap keys new``) signs every envelope with
HMAC-SHA256 (``protocol.envelope``: over version, kind, sender, sequence number, stamp and body).
A receiver that holds the key drops, and counts by reason:

* ``unsigned`` - no tag: someone outside the fleet (or a host misconfigured without the key);
* ``signature`` - a tag that does not verify: forged, corrupted, or another fleet's key;
* ``replay`` - a correctly signed envelope whose (sender, seq) was already accepted or is older
  than the replay window: a recording played back. Sequence numbers come from the sender's
  store, which continues them across restarts, so a restarted agent is never mistaken for one.

Replay checks apply to live subscriptions only: resync replies re-deliver old envelopes on purpose
(the store's revisions make them no-ops), and they are still signature-checked.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from protocol import envelope
from protocol.envelope import Envelope, ReplayGuard
from protocol.errors import DecodeError
from protocol.messages import Message


class FleetKeyError(ValueError):
    """The fleet key file is missing, malformed or readable by others."""


def load_fleet_key(path: str | Path, strict_permissions: bool = True) -> bytes:
    """The key in ``path`` (hex text, at least 16 bytes); refuses a group/world-readable file."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text().strip()
    except OSError as err:
        raise FleetKeyError(f"{p}: cannot read fleet key: {err.strerror or err}") from None
    if strict_permissions and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise FleetKeyError(f"{p}: fleet key is readable by other users (mode "
                            f"{stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise FleetKeyError(f"{p}: fleet key must be hex text (as `magicmap keys new` writes)"
                            ) from None
    if len(key) < 16:
        raise FleetKeyError(f"{p}: fleet key is {len(key)} bytes; at least 16 are needed")
    return key


class FleetAuth:
    """Seal outgoing envelopes and open incoming ones under one fleet key.

    ``open`` raises :class:`protocol.errors.DecodeError` (reasons ``unsigned``, ``signature``,
    ``replay`` and every decoder reason), so the caller's one reject path counts them all.
    """

    def __init__(self, key: bytes, replay_window: int = 1024) -> None:
        if not isinstance(key, bytes) or len(key) < 16:
            raise ValueError("the fleet key must be at least 16 bytes")
        self._key = key
        self.guard = ReplayGuard(window=replay_window)

    @classmethod
    def from_file(cls, path: str | Path) -> FleetAuth:
        return cls(load_fleet_key(path))

    def seal(self, msg: Message, sender: str, seq: int, stamp: float) -> bytes:
        return envelope.encode(msg, sender=sender, seq=seq, stamp=stamp, key=self._key)

    def open(self, data: bytes, key_expr: str | None, live: bool = True) -> Envelope:
        env = envelope.decode(data, key_expr=key_expr, key=self._key)
        if live:
            self.guard.check(env)
        return env

    def open_stored(self, data: bytes, key_expr: str | None) -> Envelope:
        """Replay from one's own store: verified, never replay-checked."""
        return self.open(data, key_expr, live=False)


def key_file_mode_ok(path: str | Path) -> bool:
    return not os.stat(path).st_mode & (stat.S_IRWXG | stat.S_IRWXO)


__all__ = ["DecodeError", "FleetAuth", "FleetKeyError", "load_fleet_key", "key_file_mode_ok"]
