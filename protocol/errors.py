"""The one error the wire decoder raises.

Whatever bytes arrive, :func:`protocol.envelope.decode` either returns an envelope whose body
passed every check or raises :class:`DecodeError`. The runtime counts rejects by ``reason`` and
logs each (key, reason) once, so reasons are short stable codes, and the message is for people.
"""

from __future__ import annotations

#: Every reason code the decoder (and :class:`protocol.envelope.ReplayGuard`) uses, with what it
#: means. ``docs/protocol.md`` lists the same table for users.
REASONS: dict[str, str] = {
    "size": "the payload is empty or larger than the decoder accepts",
    "msgpack": "the bytes are not one well-formed msgpack value",
    "envelope": "the msgpack value is not an envelope (missing, extra or mistyped fields)",
    "version": "the protocol version is not one this build supports",
    "kind": "the envelope names a body kind this build does not know",
    "frame": "a frame (several envelopes of one sender, protocol.frames) is malformed",
    "unsigned": "a fleet key is configured but the envelope carries no signature",
    "signature": "the signature does not verify under the sender's key in the roster (or "
                 "the legacy fleet key)",
    "unknown-sender": "the sender is not in the fleet roster",
    "revoked": "the sender was revoked by a roster update",
    "unauthorised": "the sender's role may not publish on this key (agent.security.policy)",
    "schema": "the body does not satisfy its model (types, ranges, finiteness, PSD, names)",
    "grid": "a submap grid's compressed channels do not decompress to its width x height",
    "key-mismatch": "the key the message arrived on disagrees with the body (or is not a key)",
    "replay": "the sender's sequence number was already seen or is too old",
    "delta-rebuild": "the full grid rebuilt from a delta does not verify as what the sender "
                     "signed: resync fetches the full grid",
    "internal": "an unexpected failure inside the decoder (a bug: please report it)",
}


class DecodeError(ValueError):
    """A payload was rejected. ``reason`` is a short code from :data:`REASONS`; ``message`` says
    where and why in words; ``key_expr`` is the key it arrived on, when known."""

    def __init__(self, reason: str, message: str, key_expr: str | None = None) -> None:
        if reason not in REASONS:  # a programming error in this package, never input-driven
            raise AssertionError(f"unknown DecodeError reason {reason!r}")
        self.reason = reason
        self.message = message
        self.key_expr = key_expr
        where = f" on {key_expr!r}" if key_expr else ""
        super().__init__(f"{reason}{where}: {message}")

    def __reduce__(self):  # keep reason/detail when pickled across processes
        return (type(self), (self.reason, self.message, self.key_expr))


__all__ = ["DecodeError", "REASONS"]
