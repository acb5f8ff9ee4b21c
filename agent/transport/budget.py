"""The send budget: a token bucket in bits per second and a priority queue with replacement.

Why this shape: the paper's UGVs shared a thin radio (about 10 kbit/s each), so what an agent
sends is decided here, not by Zenoh. Three priority classes share one bucket:

* ``CONTROL`` - lockdowns, constraints, operator input: small and never to be starved;
* ``POSE`` - a robot's current pose: small, periodic;
* ``GRID`` - submap grids: large, and only the newest revision of an open submap matters, so a
  newer payload for the same key *replaces* the queued one in place (keeping its place in line).

A message larger than the bucket depth (a big closed grid) is still sent whole: while it is
next in line the bucket may fill up to its size (the burst is one largest message), and it goes
once its own tokens are there. Tokens are never borrowed for it, so a lockdown queued right
after a big grid waits only for its own few bytes, and the long-run rate is exactly the budget.
Nothing here knows about Zenoh, asyncio or wall time: callers pass ``now`` in seconds of the
shared (possibly simulated) clock.
"""

from __future__ import annotations

import enum
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from itertools import count


class MessageClass(enum.IntEnum):
    """Priority classes; a lower value is sent first."""

    CONTROL = 0
    POSE = 1
    GRID = 2


class TokenBucket:
    """Bits-per-second token bucket on an external clock that can save up for one big message.

    ``rate_bps`` may be ``None`` (unlimited). The bucket starts full. A fault-injected bandwidth
    cap changes the rate with :meth:`set_rate`, which first credits the time elapsed at the old
    rate so a change never mints or loses tokens retroactively.
    """

    def __init__(self, rate_bps: float | None, capacity_bits: float, now: float) -> None:
        _check_rate(rate_bps)
        if not (math.isfinite(capacity_bits) and capacity_bits > 0):
            raise ValueError(f"token bucket capacity must be positive bits, got {capacity_bits!r}")
        self.rate_bps = rate_bps
        self.capacity_bits = float(capacity_bits)
        self._tokens = float(capacity_bits)
        self._last = float(now)
        self._awaited = 0.0  # size of the message waiting for tokens, if bigger than the depth

    def _refill(self, now: float) -> None:
        """Credit the time since the last call, up to the depth or the awaited message's size.

        Refilling never takes tokens away: what was saved up for a big message stays until
        spent. Time never runs backwards for the bucket (a clock hiccup must not mint tokens).
        """
        dt = max(0.0, now - self._last)
        self._last = max(self._last, now)
        top = max(self.capacity_bits, self._awaited)
        if self.rate_bps is None:
            self._tokens = max(self._tokens, top)
        else:
            self._tokens = max(self._tokens, min(top, self._tokens + dt * self.rate_bps))

    def set_rate(self, rate_bps: float | None, now: float) -> None:
        """Switch to ``rate_bps`` from ``now`` on."""
        if rate_bps == self.rate_bps:
            return
        _check_rate(rate_bps)
        self._refill(now)
        self.rate_bps = rate_bps

    def tokens(self, now: float) -> float:
        """Bits available at ``now`` (negative while in debt)."""
        self._refill(now)
        return self._tokens

    def wait_time(self, size_bits: float, now: float) -> float:
        """Clock seconds until a message of ``size_bits`` may go (0 when it may go now).

        Asking for an oversized message lets the bucket fill up to that size.
        """
        self._refill(now)  # up to now at the old ceiling, then save up for this message
        self._awaited = size_bits
        deficit = size_bits - self._tokens
        if deficit <= 0 or self.rate_bps is None:
            return 0.0
        return deficit / self.rate_bps

    def refund(self, size_bits: float, now: float) -> None:
        """Give back ``size_bits`` charged for bytes that did not go on the wire (a frame is
        smaller than its messages alone), never above the bucket's depth."""
        self._refill(now)
        if self.rate_bps is not None and size_bits > 0:
            top = max(self.capacity_bits, self._awaited)
            self._tokens = max(self._tokens, min(top, self._tokens + size_bits))

    def consume(self, size_bits: float, now: float) -> None:
        """Take ``size_bits`` (after ``wait_time`` said 0; or a sent query's few bytes, which
        may leave the bucket briefly in debt)."""
        self._refill(now)
        self._awaited = 0.0
        if self.rate_bps is not None:
            self._tokens -= size_bits


def _check_rate(rate_bps: float | None) -> None:
    if rate_bps is not None and not (math.isfinite(rate_bps) and rate_bps > 0):
        raise ValueError(f"token bucket rate must be a positive number of bit/s, got {rate_bps!r}")


@dataclass
class QueuedMessage:
    """One message waiting for tokens."""

    key: str
    payload: bytes
    cls: MessageClass
    attachment: bytes = b""
    enqueued_at: float = 0.0
    reservation: int | None = None
    """Set for a bandwidth reservation (nothing is sent; ``reserved_bytes`` is its cost)."""
    reserved_bytes: int = 0
    charged_bits: float = 0.0
    """What the bucket took for it when it went (its size times the copies a shared link
    carries)."""
    order: int = 0
    """Queue position (set by :meth:`SendQueue.push`; kept when a newer payload replaces it)."""

    @property
    def size_bytes(self) -> int:
        """What the message costs: key, payload and attachment, i.e. what Zenoh carries."""
        if self.reservation is not None:
            return self.reserved_bytes
        return len(self.key) + len(self.payload) + len(self.attachment)


@dataclass
class EnqueueResult:
    replaced: bool = False
    evicted: list[QueuedMessage] = field(default_factory=list)


@dataclass
class SendQueue:
    """Per-class FIFO queues; a replaceable message is keyed by its Zenoh key.

    ``max_per_class`` and ``max_bytes_per_class`` bound memory when the budget is far too small
    for the traffic (or the agent is alone and holding what it sends): the oldest messages of
    the class are evicted, and reported, rather than the queue growing without bound.
    Reservations (bandwidth spent by other means) wait in their class's line like messages but
    are kept apart so that they can be served while messages are held.
    """

    max_per_class: int = 10_000
    max_bytes_per_class: int = 64 * 1024 * 1024
    _queues: dict[MessageClass, OrderedDict] = field(
        default_factory=lambda: {c: OrderedDict() for c in MessageClass}
    )
    _reserved: dict[MessageClass, OrderedDict] = field(
        default_factory=lambda: {c: OrderedDict() for c in MessageClass}
    )
    _bytes: dict[MessageClass, int] = field(default_factory=lambda: dict.fromkeys(MessageClass, 0))
    _ids: count = field(default_factory=count)

    def push(self, msg: QueuedMessage, replace: bool = True) -> EnqueueResult:
        """Queue ``msg``; with ``replace`` a queued message with the same key is overwritten."""
        result = EnqueueResult()
        if msg.reservation is not None:
            msg.order = next(self._ids)
            self._reserved[msg.cls][msg.order] = msg
            return result
        q = self._queues[msg.cls]
        slot = ("k", msg.key) if replace else ("n", next(self._ids))
        old = q.get(slot)
        if old is not None:
            result.replaced = True
            msg.order = old.order
            self._bytes[msg.cls] += msg.size_bytes - old.size_bytes
            q[slot] = msg  # assignment keeps the older message's place in line
        else:
            msg.order = next(self._ids)
            q[slot] = msg
            self._bytes[msg.cls] += msg.size_bytes
        while len(q) > 1 and (
            len(q) > self.max_per_class or self._bytes[msg.cls] > self.max_bytes_per_class
        ):
            _, evicted = q.popitem(last=False)
            self._bytes[msg.cls] -= evicted.size_bytes
            result.evicted.append(evicted)
        return result

    def peek(self, reservations_only: bool = False) -> QueuedMessage | None:
        """What goes next: the oldest entry of the highest-priority non-empty class."""
        for c in MessageClass:
            r = next(iter(self._reserved[c].values()), None)
            m = None if reservations_only else next(iter(self._queues[c].values()), None)
            if r is not None and (m is None or r.order < m.order):
                return r
            if m is not None:
                return m
        return None

    def remove(self, msg: QueuedMessage) -> None:
        """Take ``msg`` (as returned by :meth:`peek`) out of the queue."""
        if msg.reservation is not None:
            self._reserved[msg.cls].pop(msg.order, None)
            return
        q = self._queues[msg.cls]
        head = next(iter(q), None)  # what peek returned, in the usual case
        slots = [head] if head is not None and q[head] is msg else [k for k, v in q.items()
                                                                      if v is msg]
        for slot in slots:
            del q[slot]
            self._bytes[msg.cls] -= msg.size_bytes

    def pop(self, reservations_only: bool = False) -> QueuedMessage | None:
        msg = self.peek(reservations_only)
        if msg is not None:
            self.remove(msg)
        return msg

    def depth(self, cls: MessageClass | None = None) -> int:
        """Messages queued (reservations not counted)."""
        if cls is not None:
            return len(self._queues[cls])
        return sum(len(q) for q in self._queues.values())

    def reservations(self) -> int:
        return sum(len(r) for r in self._reserved.values())

    def queued_bytes(self, cls: MessageClass) -> int:
        return self._bytes[cls]

    def __len__(self) -> int:
        return self.depth()
