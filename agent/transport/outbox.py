"""The budgeted send path of one transport: a token bucket on the shared clock, the priority
queue (CONTROL > POSE > GRID, same-key replacement) and reservations, drained by one sender
task. Why and how: ``docs/transport.md`` ("Budget").

The outbox decides *when* a message may go; the session's ``put`` sends it, and the session's
``excluded`` names the agents fault rules keep it from. With ``frame_linger_s`` a message
that may go (its tokens paid) waits up to that long for others to share one put, a frame
(``put_frame``: ``agent.transport.framing``).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass

from agent.clock import Clock
from agent.transport.budget import (
    EnqueueResult,
    MessageClass,
    QueuedMessage,
    SendQueue,
    TokenBucket,
)
from agent.transport.faults import FaultPlan
from agent.transport.options import TransportOptions
from agent.transport.stats import TransportStats
from agent.transport.wire import encode_attachment
from protocol import keys


@dataclass
class _Reservation:
    """A pseudo-message: budget taken in priority order for bytes sent other than by publish
    (query replies, ``Transport.reserve``)."""

    future: asyncio.Future
    counted: bool = True


class Outbox:
    """Queue, bucket and sender loop; every method runs on the event loop."""

    def __init__(self, options: TransportOptions, agent_id: str, clock: Clock,
                 stats: TransportStats, faults: FaultPlan | None,
                 next_seq: Callable[[], int], put: Callable[[QueuedMessage], None],
                 excluded: Callable[[str, float], frozenset[str]],
                 holding: Callable[[], bool], copies: Callable[[], int] = lambda: 1,
                 put_frame: Callable[[list[QueuedMessage]], int | None] | None = None
                 ) -> None:
        self.options = options
        self.agent_id = agent_id
        self.clock = clock
        self.stats = stats
        self.faults = faults
        self._next_seq = next_seq
        self._put = put
        self._put_frame = put_frame
        self._frame: list[QueuedMessage] = []  # sent (paid for), waiting to share one put
        self._frame_bytes = 0
        self._frame_urgent = False  # operator input waits in the frame
        self._frame_due = 0.0
        self._excluded = excluded
        self._holding = holding
        self._copies = copies if options.shared_link else (lambda: 1)
        self.queue = SendQueue(max_per_class=options.max_queue_per_class,
                               max_bytes_per_class=options.max_queue_bytes_per_class)
        self._reservations: dict[int, _Reservation] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._idle: asyncio.Event | None = None
        self.bucket: TokenBucket | None = None
        self.waiting = "not started"
        """What the sender waits for: ``work``, ``tokens`` (and for which head) or ``sending``."""

    def start(self, loop: asyncio.AbstractEventLoop, now: float) -> None:
        """Fill the bucket (``burst_bits``, or two seconds of budget, at least 8 kbit)."""
        self._loop = loop
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        rate = self.options.budget_bps
        burst = self.options.burst_bits
        if burst is None:
            burst = max(8_000.0, 2.0 * rate) if rate is not None else 8_000.0
        self.bucket = TokenBucket(rate, burst, now)

    def push(self, msg: QueuedMessage, replace: bool) -> EnqueueResult:
        res = self.queue.push(msg, replace=replace)
        if res.replaced:
            self.stats.classes[msg.cls].replaced += 1
        for evicted in res.evicted:
            self.stats.classes[evicted.cls].evicted += 1
        self.wake(busy=True)
        return res

    def wake(self, busy: bool = False) -> None:
        """Let the sender re-check (a message queued, a peer joined, a fault window moved)."""
        if busy and self._idle is not None:
            self._idle.clear()
        if self._wake is not None:
            self._wake.set()

    async def wait_for_tokens(self, nbytes: int, cls: MessageClass, counted: bool) -> None:
        """Wait in priority order until ``nbytes`` of budget is ours, and spend it."""
        fut = self._loop.create_future()
        rid = self._next_seq()
        self._reservations[rid] = _Reservation(fut, counted)
        placeholder = QueuedMessage(
            "", b"", MessageClass(cls), reservation=rid, reserved_bytes=max(0, int(nbytes)),
            enqueued_at=self.clock.now(),
        )
        self.queue.push(placeholder, replace=False)
        self.wake(busy=True)
        try:
            await fut
        except asyncio.CancelledError:
            # given up before its turn (the asker stopped waiting): it must not spend tokens
            # nor keep the messages behind it waiting
            if not fut.done() or fut.cancelled():
                self.queue.remove(placeholder)
                self._reservations.pop(rid, None)
            raise

    def send_frame(self) -> None:
        """Put the messages waiting for a frame now (one alone goes as a plain put). Each
        was charged its own size; what the frame saved (one signature for all, zstd) goes
        back to the bucket, so the budget paces the bytes on the wire."""
        batch, alone = self._frame, self._frame_bytes  # the messages' sizes alone
        self._frame, self._frame_bytes = [], 0
        self._frame_urgent = False
        if len(batch) == 1 or (batch and self._put_frame is None):
            for m in batch:
                self._put(m)
        elif batch:
            sent = self._put_frame(batch)
            if sent is not None and sent < alone and self.bucket is not None:
                charged = sum(m.charged_bits for m in batch)
                refund = charged * (1.0 - sent / alone)
                self.bucket.refund(refund, self.clock.now())
                self.stats.refunded_bits += refund

    def _add_to_frame(self, msg: QueuedMessage, now: float) -> None:
        if not self._frame:
            self._frame_due = now + self.options.frame_linger_s
        self._frame.append(msg)
        self._frame_bytes += msg.size_bytes
        self._frame_urgent = self._frame_urgent or _urgent(msg.key)
        if (len(self._frame) >= self.options.frame_max_messages
                or self._frame_bytes >= self.options.frame_max_bytes):
            self.send_frame()

    def _frame_wait(self, now: float, scale: float) -> float | None:
        """Wall seconds until the waiting frame is due (None: no frame waits)."""
        return max(0.0, (self._frame_due - now) / scale) if self._frame else None

    async def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until everything queued has been sent (or dropped); False on timeout."""
        try:
            await asyncio.wait_for(self._idle.wait(), timeout_s)
            return True
        except TimeoutError:
            return False

    def cancel_reservations(self) -> None:
        for r in self._reservations.values():
            if not r.future.done():
                r.future.cancel()

    def rate(self, now: float) -> float | None:
        """The budget now: the configured rate, or a fault rule's lower cap."""
        rate = self.options.budget_bps
        if self.faults is not None:
            cap = self.faults.bandwidth_cap_bps(self.agent_id, now)
            if cap is not None:
                rate = cap if rate is None else min(rate, cap)
        return rate

    def charge_debt(self, nbytes: int, now: float) -> None:
        """Charge bytes already sent (a query) without waiting; debt at most one bucket deep."""
        b = self.bucket
        b.set_rate(self.rate(now), now)
        allowed = b.tokens(now) + b.capacity_bits
        b.consume(min(8.0 * nbytes, max(0.0, allowed)), now)

    def state(self) -> dict:
        """What the sender is doing now and what is at the head of its queue (diagnostics)."""
        head = self.queue.peek()
        now = self.clock.now()
        out: dict = {"waiting": self.waiting, "reservations": self.queue.reservations()}
        if self.bucket is not None:
            out["tokens_bits"] = self.bucket.tokens(now)
        if head is not None:
            out["head"] = {"class": head.cls.name, "bytes": head.size_bytes,
                           "reservation": head.reservation is not None,
                           "queued_s": now - head.enqueued_at if head.enqueued_at else None}
        return out

    async def run(self) -> None:
        """The sender: the next message by priority, when the bucket holds its bits."""
        assert self.bucket is not None
        bucket = self.bucket
        scale = float(getattr(self.clock, "scale", 1.0) or 1.0)
        while True:
            holding = self._holding()
            if self._frame and not holding and self.clock.now() >= self._frame_due:
                self.send_frame()
            msg = self.queue.peek(reservations_only=holding)
            if msg is None and self._frame and self._frame_urgent and not holding:
                self.send_frame()  # operator input waits for what is queued with it, no longer
                continue
            if msg is None:
                frame_wait = None if holding else self._frame_wait(self.clock.now(), scale)
                if not len(self.queue) and not self._frame:
                    self._idle.set()
                self._wake.clear()
                self.waiting = "held" if len(self.queue) else "work"
                if frame_wait is None:
                    await self._wake.wait()
                else:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), frame_wait)
                continue
            now = self.clock.now()
            if msg.reservation is None and self.faults is not None and self.faults.cut_off(
                self.agent_id, now
            ):
                self.queue.remove(msg)
                self.stats.classes[msg.cls].dropped_fault += 1
                continue
            bucket.set_rate(self.rate(now), now)
            # on a shared link a put crosses it once per subscriber; a reply goes to one asker
            bits = 8.0 * msg.size_bytes * (1 if msg.reservation is not None else self._copies())
            wait = bucket.wait_time(bits, now)
            if wait > 0:
                self.waiting = "tokens"
                self._wake.clear()
                frame_wait = self._frame_wait(now, scale)
                try:
                    await asyncio.wait_for(
                        self._wake.wait(), min(wait / scale, self.options.max_wait_s,
                                               frame_wait if frame_wait is not None else 1e9)
                    )
                except TimeoutError:
                    pass
                continue
            self.waiting = "sending"
            self.queue.remove(msg)
            if msg.reservation is None:
                seq = self._next_seq()
                excluded = self._excluded(f"{msg.key}#{seq}", now)
                msg.attachment = encode_attachment(self.agent_id, msg.cls, seq, excluded)
            bucket.consume(bits, now)
            msg.charged_bits = bits
            if msg.reservation is not None:
                r = self._reservations.pop(msg.reservation, None)
                if r is not None and r.counted:
                    self.stats.reserved_bytes += msg.size_bytes
                if r is not None and not r.future.done():
                    r.future.set_result(None)
                continue
            if self.options.frame_linger_s > 0 and self._put_frame is not None:
                self._add_to_frame(msg, now)
            else:
                self._put(msg)


_URGENT_KINDS = frozenset({keys.Kind.OPERATOR_CONSTRAINT, keys.Kind.OPERATOR_SWITCH})


def _urgent(key: str) -> bool:
    """Operator input closes the waiting frame as soon as nothing else is ready to send: a
    person's edit of the map does not wait ``frame_linger_s`` for company, and it is rare
    enough to cost no traffic. Lockdowns wait like the rest: a third of the GCS's envelopes,
    and flushing on each cost some 1.5 % of the fleet's bytes in the demo (a key that does not
    parse is not urgent)."""
    try:
        return keys.parse(key).kind in _URGENT_KINDS
    except ValueError:
        return False
