"""Counters the transport keeps per message class, and their report form.

Why a separate module: the demo report shows "bytes per robot per second by class", and a test
must be able to check that what was counted is what went on the wire. Counters touched from
Zenoh's threads (receive-side drops) go through a lock; the rest are updated on the event loop.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass, field

from agent.transport.budget import MessageClass


@dataclass
class ClassCounters:
    sent_messages: int = 0
    sent_bytes: int = 0
    """Key + payload + attachment of every put that went out."""
    reply_bytes: int = 0
    """Bytes of query replies this agent answered with (charged to the bucket when the
    queryable is budgeted)."""
    replaced: int = 0
    """Queued messages overwritten by a newer payload for the same key before they went out."""
    evicted: int = 0
    """Queued messages thrown away because the class queue was full."""
    dropped_fault: int = 0
    """Messages not sent because a fault rule cut this agent off."""
    received_messages: int = 0
    received_bytes: int = 0
    dropped_rx_fault: int = 0
    """Messages received but discarded by a fault rule (link down, partition, drop fraction)."""


@dataclass
class TransportStats:
    """All counters of one transport."""

    classes: dict[MessageClass, ClassCounters] = field(
        default_factory=lambda: {c: ClassCounters() for c in MessageClass}
    )
    rx_overflow: int = 0
    """Samples dropped because the hand-off queue to the event loop was full."""
    rx_unclassified: int = 0
    """Samples received without a magicmap attachment (foreign publishers)."""
    frames_sent: int = 0
    """Frames put (``protocol.frames``: several sent messages in one put, one signature)."""
    framed_messages: int = 0
    """Messages that went in those frames (counted in their classes too)."""
    refunded_bits: float = 0.0
    """Budget given back because frames were smaller than their messages alone."""
    frames_received: int = 0
    rx_bad_frames: int = 0
    """Frames dropped unopened: malformed, or not from the agent their key names."""
    handler_errors: int = 0
    """Exceptions raised by subscriber / queryable handlers (logged, never fatal)."""
    queries_answered: int = 0
    queries_dropped: int = 0
    replies_abandoned: int = 0
    """Budgeted replies dropped unsent: the asker had stopped waiting before their turn."""
    gets: int = 0
    query_bytes: int = 0
    """Bytes of the queries this agent sent (selector + attachment), charged to the bucket."""
    reserved_bytes: int = 0
    """Bytes spent through ``Transport.reserve`` (sent by other means than publish)."""
    observer_reply_bytes: int = 0
    """Bytes of replies to queries from outside the fleet (no magicmap attachment: a user's
    ``magicmap query``, the demo's observer), kept apart from the classes' ``reply_bytes`` so
    the fleet's own traffic is not confused with what someone watching it asked for."""
    by_kind: dict[str, list[int]] = field(default_factory=dict)
    """``kind -> [messages, bytes]`` of what went out, by what the key names (``submap_grid``,
    ``constraint``, ...; replies as ``reply:<kind>``, observer replies as ``observer:<kind>``):
    the breakdown that says where a robot's bytes go, beyond the three priority classes."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count_kind(self, kind: str, nbytes: int) -> None:
        row = self.by_kind.setdefault(kind, [0, 0])
        row[0] += 1
        row[1] += nbytes

    def count_rx_drop(self, cls: MessageClass | None) -> None:
        with self._lock:
            self.classes[cls if cls is not None else MessageClass.GRID].dropped_rx_fault += 1

    def count_query_drop(self) -> None:
        with self._lock:
            self.queries_dropped += 1

    def as_dict(self, elapsed_s: float) -> dict:
        """A JSON-ready snapshot; rates are per second of the shared clock."""
        with self._lock:
            per_class = {}
            for c, k in self.classes.items():
                d = asdict(k)
                d["kbit_per_s"] = _kbps(k.sent_bytes + k.reply_bytes, elapsed_s)
                per_class[c.name] = d
            total = self.query_bytes + sum(
                k.sent_bytes + k.reply_bytes for k in self.classes.values()
            )
            return {
                "elapsed_s": elapsed_s,
                "classes": per_class,
                "sent_bytes": total,
                "kbit_per_s": _kbps(total, elapsed_s),
                "rx_overflow": self.rx_overflow,
                "rx_unclassified": self.rx_unclassified,
                "handler_errors": self.handler_errors,
                "frames_sent": self.frames_sent, "framed_messages": self.framed_messages,
                "refunded_bytes": int(self.refunded_bits // 8),
                "frames_received": self.frames_received, "rx_bad_frames": self.rx_bad_frames,
                "queries_answered": self.queries_answered,
                "queries_dropped": self.queries_dropped,
                "replies_abandoned": self.replies_abandoned,
                "gets": self.gets,
                "query_bytes": self.query_bytes,
                "reserved_bytes": self.reserved_bytes,
                "observer_reply_bytes": self.observer_reply_bytes,
                "by_kind": {k: {"messages": m, "bytes": b}
                            for k, (m, b) in sorted(self.by_kind.items())},
            }


def _kbps(nbytes: int, elapsed_s: float) -> float:
    return nbytes * 8 / 1000.0 / elapsed_s if elapsed_s > 0 else 0.0
