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

    @property
    def size_bytes(self) -> int:
        """What the message costs: key, payload and attachment, i.e. what Zenoh carries."""
        if self.reservation is not None:
            return self.reserved_bytes
        return len(self.key) + len(self.payload) + len(self.attachment)


@dataclass
class EnqueueResult:
    replaced: bool = False
    evicted: QueuedMessage | None = None


@dataclass
class SendQueue:
    """Per-class FIFO queues; a replaceable message is keyed by its Zenoh key.

    ``max_per_class`` bounds memory when the budget is far too small for the traffic: the oldest
    message of the class is evicted (and reported) rather than growing without bound.
    """

    max_per_class: int = 10_000
    _queues: dict[MessageClass, OrderedDict] = field(
        default_factory=lambda: {c: OrderedDict() for c in MessageClass}
    )
    _ids: count = field(default_factory=count)

    def push(self, msg: QueuedMessage, replace: bool = True) -> EnqueueResult:
        """Queue ``msg``; with ``replace`` a queued message with the same key is overwritten."""
        q = self._queues[msg.cls]
        result = EnqueueResult()
        slot = ("k", msg.key) if replace else ("n", next(self._ids))
        if slot in q:
            result.replaced = True
            q[slot] = msg  # assignment keeps the older message's place in line
            return result
        if len(q) >= self.max_per_class:
            _, result.evicted = q.popitem(last=False)
        q[slot] = msg
        return result

    def peek(self) -> QueuedMessage | None:
        """The message that goes next: oldest of the highest-priority non-empty class."""
        for c in MessageClass:
            q = self._queues[c]
            if q:
                return next(iter(q.values()))
        return None

    def pop(self) -> QueuedMessage | None:
        for c in MessageClass:
            q = self._queues[c]
            if q:
                return q.popitem(last=False)[1]
        return None

    def depth(self, cls: MessageClass | None = None) -> int:
        if cls is not None:
            return len(self._queues[cls])
        return sum(len(q) for q in self._queues.values())

    def queued_bytes(self, cls: MessageClass) -> int:
        return sum(m.size_bytes for m in self._queues[cls].values())

    def __len__(self) -> int:
        return self.depth()
