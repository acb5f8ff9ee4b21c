"""One agent's Zenoh session: budgeted publishing, subscriptions, queries and fleet membership.

Why it looks like this:

* ONE Zenoh session per agent (zenoh-python's examples open a session once and declare
  everything on it).
* Zenoh calls our callbacks on its own threads. They do only constant-time work: parse the
  small attachment, apply receive-side fault rules, and hand the sample to the asyncio loop with
  ``loop.call_soon_threadsafe``. A bounded count of samples in flight protects the loop; beyond
  it a sample is dropped and counted (``stats()["rx_overflow"]``) - resync recovers it later.
* Everything an agent sends goes through one token bucket (``agent.transport.budget``) in
  priority order CONTROL > POSE > GRID, with same-key replacement. The bucket runs on the shared
  clock, so a simulated fleet running 10x faster than real time sends 10x more per wall second
  and exactly its budget per simulated second. While no other agent is reachable the queue is
  held (``hold_when_alone``) and goes out once a peer appears: one put per item reaches every
  peer, where resync would send one reply per peer.
* Fault rules (``agent.faults``) are applied on send (a cut-off agent sends nothing) and on
  receive (a message from a cut-off, partitioned or randomly dropped link is discarded), and the
  membership the runtime sees is Zenoh liveliness *and* fault reachability, so a fault-injected
  dropout looks to the rest of the agent exactly like a real one.

Keys are full Zenoh keys inside the fleet's key-space (``magicmap/<fleet>/...``; see
``Transport.prefix``); a key outside it is refused so two fleets on one network never mix.
All public methods are called on the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from itertools import count
from typing import Any, Literal, Protocol

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from agent.faults import FaultPlan
from agent.transport.budget import MessageClass, QueuedMessage, SendQueue, TokenBucket
from agent.transport.stats import TransportStats
from agent.transport.wire import (
    UNKNOWN_SENDER,
    Attachment,
    decode_attachment,
    encode_attachment,
)
from protocol import keys

log = logging.getLogger(__name__)

SubscribeHandler = Callable[[str, bytes], Any]
"""``handler(key, payload)``; may be a plain function or a coroutine function."""
QueryHandler = Callable[[str, dict[str, str]], Awaitable[list[tuple[str, bytes]]]]
"""``async handler(key, params) -> [(reply_key, payload), ...]``; ``key`` is the query's key
expression (it may hold wildcards), each ``reply_key`` a concrete key it matches."""
MembershipCallback = Callable[[str, bool], Any]


class TransportError(RuntimeError):
    """The session could not be opened (port in use, no router reachable...); says which."""


class ClockLike(Protocol):
    """Anything with ``now()`` in seconds (``agent.clock.Clock``); ``scale`` is optional."""

    def now(self) -> float: ...


class _WallClock:
    """Used when no clock is given: monotonic wall seconds."""

    scale = 1.0

    def now(self) -> float:
        return time.monotonic()


class TransportOptions(BaseModel):
    """How the session reaches the fleet and what it may send.

    Defaults: peer mode with multicast scouting, as on a robot LAN. Tests and single-host fleets
    give explicit ``tcp/127.0.0.1:<port>`` endpoints and turn scouting off so that runs side by
    side never find each other.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    budget_bps: float | None = Field(default=10_000.0, gt=0)
    """Send budget in bits per second of clock time; None = unlimited."""
    burst_bits: float | None = Field(default=None, gt=0)
    """Bucket depth; None = two seconds of budget (at least 8 kbit). A larger message still goes
    whole: while it is next in line the bucket saves up to its size."""
    max_queue_per_class: int = Field(default=10_000, gt=0)
    max_queue_bytes_per_class: int = Field(default=64 * 1024 * 1024, gt=0)
    hold_when_alone: bool = True
    """While no other agent is reachable, keep what is queued (newer revisions still replacing
    older ones) instead of sending it into the void; it goes out, once, when a peer appears.
    A robot back from a dropout thus delivers its outage's work to every peer with one put per
    item rather than one resync reply per peer."""
    max_pending_rx: int = Field(default=10_000, gt=0)
    """Samples handed to the loop but not yet handled; beyond this they are dropped, counted."""
    membership_poll_s: float = Field(default=0.05, gt=0)
    """Wall seconds between re-evaluations of fault rules for membership changes (only with
    fault rules; at a 3x clock 0.2 s of wall was 0.6 s of robot time before a return was
    noticed)."""
    max_wait_s: float = Field(default=0.25, gt=0)
    """Longest wall sleep of the sender before it re-reads clock and fault rules."""
    tx_queue_batches: int = Field(default=16, ge=1, le=16)
    """Zenoh link queue depth (batches) for the priorities we use (Zenoh's default: 2)."""
    drop_wait_ms: float = Field(default=50.0, gt=0, le=1000)
    """How long a put may wait for room in a full link queue before Zenoh drops it (Zenoh's
    default, 1 ms, lost most of a burst of large grids on a loaded 2-core machine)."""
    lease_s: float = Field(default=10.0, ge=0.5, le=3600)
    """Zenoh link lease (wall seconds): a link silent this long is closed and the peer's
    liveliness token withdrawn. Zenoh's default is 10 s; a shorter lease notices a real
    outage (and so the return that follows it) sooner, for keep-alives every lease / 4."""
    rejoin_gap_s: float | None = Field(default=10.0, gt=0)
    """Clock seconds: a member not heard from for this long and then heard again is reported
    to the membership callbacks as (re)joining, so resync starts at once after an outage too
    short for the lease to notice (or one the link layer hid). None turns this off.
    (A whole fleet that falls silent, robots parked and nothing to send, also reads as an
    outage on the first sample after it: one digest round with each member, a summary each.)"""

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for i, ep in enumerate(v):
            if "/" not in ep or any(ch.isspace() for ch in ep):
                raise ValueError(f"endpoint [{i}] {ep!r} is not a locator like tcp/127.0.0.1:7447")
        return v

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        # The budget already paces what we send; Zenoh's queue only has to absorb a burst.
        queue = "transport/link/tx/queue"
        for prio in ("interactive_high", "data_high", "data"):
            conf.insert_json5(f"{queue}/size/{prio}", str(self.tx_queue_batches))
        conf.insert_json5(f"{queue}/congestion_control/drop/wait_before_drop",
                          str(int(self.drop_wait_ms * 1000)))
        conf.insert_json5("transport/link/tx/lease", str(int(round(self.lease_s * 1000))))
        return conf


_ZENOH_PRIORITY = {
    MessageClass.CONTROL: zenoh.Priority.INTERACTIVE_HIGH,
    MessageClass.POSE: zenoh.Priority.DATA_HIGH,
    MessageClass.GRID: zenoh.Priority.DATA,
}


@dataclass
class _Reservation:
    """A pseudo-message: budget taken in priority order for bytes sent other than by publish
    (query replies, ``Transport.reserve``)."""

    future: asyncio.Future
    counted: bool = True


class Transport:
    """The agent's one Zenoh session (see the module docstring)."""

    def __init__(
        self,
        options: TransportOptions,
        fleet: str,
        agent_id: str,
        clock: ClockLike | None = None,
        faults: FaultPlan | None = None,
    ) -> None:
        for what, v in (("fleet", fleet), ("agent_id", agent_id)):
            if not v or any(ch in v for ch in "/*$?#; \t\n"):
                raise ValueError(f"{what} {v!r} must be a non-empty Zenoh key chunk")
        self.options = options
        self.fleet = fleet
        self.agent_id = agent_id
        self.prefix = f"magicmap/{fleet}/"
        self.clock: ClockLike = clock if clock is not None else _WallClock()
        self.faults = faults if faults is not None and not faults.empty else None
        self._rule_agents = self.faults.agents() if self.faults is not None else set()
        self._stats = TransportStats()
        self._queue = SendQueue(max_per_class=options.max_queue_per_class,
                                max_bytes_per_class=options.max_queue_bytes_per_class)
        self._reservations: dict[int, _Reservation] = {}
        self._seq = count()
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self._token: Any = None
        self._tasks: list[asyncio.Task] = []
        self._handler_tasks: set[asyncio.Task] = set()
        self._wake: asyncio.Event | None = None
        self._idle: asyncio.Event | None = None
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._closed = False
        self._started_at = 0.0
        self._bucket: TokenBucket | None = None
        self._liveliness_alive: set[str] = set()
        self._members: set[str] = set()
        self._membership_cbs: list[MembershipCallback] = []
        self.was_alone = True
        """Inside a membership callback: had this agent no reachable peer before this change?
        (A join seen by an agent that was alone means *it* is the one coming back.)"""
        self._logged_errors: set[str] = set()
        self._last_heard: dict[str, float] = {}  # sender -> clock time of its last sample
        self._last_heard_any: float | None = None
        self._joined_at: dict[str, float] = {}  # member -> clock time it (re)joined
        self.reheard = 0
        """Members reported as rejoining because they were heard again after a silence."""

    # ------------------------------------------------------------------ lifecycle
    async def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Open the session, start the sender, and announce this agent (liveliness token).

        The token is declared when the code that awaited ``start()`` next yields to the loop,
        so subscribe and declare queryables right after ``start()``, before awaiting anything
        else, and peers will know them before they know this agent.
        """
        if self._session is not None:
            raise RuntimeError("transport already started")
        self._loop = loop or asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        now = self.clock.now()
        self._started_at = now
        rate = self.options.budget_bps
        burst = self.options.burst_bits
        if burst is None:
            burst = max(8_000.0, 2.0 * rate) if rate is not None else 8_000.0
        self._bucket = TokenBucket(rate, burst, now)
        conf = self.options.zenoh_config()
        # Opening may take a moment (it binds listeners, dials endpoints): keep the loop free.
        try:
            self._session = await asyncio.to_thread(zenoh.open, conf)
        except zenoh.ZError as err:
            first = str(err).split(" at /", 1)[0]  # Zenoh appends Rust source locations
            raise TransportError(
                f"agent {self.agent_id}: cannot open the Zenoh session ({self.options.mode}, "
                f"listen {self.options.listen}, connect {self.options.connect}): {first}"
            ) from None
        liveliness = self._session.liveliness()
        self._entities.append(
            liveliness.declare_subscriber(
                self.prefix + "agents/*", _direct(self._on_liveliness_sample), history=True
            )
        )
        # Announce this agent only once the caller has declared what it declares right after
        # start() (subscribers, queryables): Zenoh keeps declarations in order on each link, so
        # a peer that sees our token already routes to our subscribers, and a peer holding
        # messages for us (see hold_when_alone) does not flush them into the void.
        self._loop.call_soon(self._announce)
        self._tasks.append(self._loop.create_task(self._sender(), name="transport-sender"))
        if self.faults is not None:
            self._tasks.append(self._loop.create_task(self._fault_watch(), name="transport-faults"))

    def _announce(self) -> None:
        if not self._closed and self._session is not None and self._token is None:
            key = self.prefix + f"agents/{self.agent_id}"
            self._token = self._session.liveliness().declare_token(key)

    async def close(self, flush_timeout_s: float = 0.5) -> None:
        """Send what the budget lets go within ``flush_timeout_s`` (wall), then withdraw the
        liveliness token and close the session. Anything still queued is dropped here; it is
        in the store, and resync delivers it after a restart."""
        if self._closed:
            return
        if self._session is not None and flush_timeout_s > 0 and not self.holding:
            await self.flush(flush_timeout_s)
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
        for r in self._reservations.values():
            if not r.future.done():
                r.future.cancel()
        pending = list(self._handler_tasks)
        for t in pending:
            t.cancel()
        for t in pending:  # their `finally` finalises open queries before the session goes
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._session is not None:
            session = self._session
            token, entities = self._token, self._entities
            self._token, self._entities = None, []

            def _shutdown() -> None:
                if token is not None:
                    token.undeclare()
                for e in entities:
                    e.undeclare()
                session.close()

            await asyncio.to_thread(_shutdown)

    async def __aenter__(self) -> Transport:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ sending
    def publish(
        self, key: str, payload: bytes, cls: MessageClass, replace: bool = True
    ) -> None:
        """Queue ``payload`` under ``key``; it goes out when the budget allows, by priority.

        With ``replace`` (the default) a newer payload for a key that is still queued takes the
        queued one's place: only the newest revision of an open submap's grid is worth sending.
        """
        self._require_started()
        self._check_key(key)
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload for {key} must be bytes, got {type(payload).__name__}")
        cls = MessageClass(cls)
        # A provisional attachment sizes the message; the final one is built when it goes out.
        att = encode_attachment(self.agent_id, cls, 0)
        msg = QueuedMessage(key, bytes(payload), cls, att, enqueued_at=self.clock.now())
        res = self._queue.push(msg, replace=replace)
        counters = self._stats.classes[cls]
        if res.replaced:
            counters.replaced += 1
        for evicted in res.evicted:
            self._stats.classes[evicted.cls].evicted += 1
        self._idle.clear()
        self._wake.set()

    async def reserve(self, nbytes: int, cls: MessageClass = MessageClass.GRID) -> None:
        """Wait until ``nbytes`` of budget is ours, in priority order, and spend it.

        For bytes this agent sends by other means than ``publish`` (the transport uses it for
        query replies); counted in ``stats()["reserved_bytes"]``.
        """
        self._require_started()
        await self._wait_for_tokens(nbytes, cls, counted=True)

    async def _wait_for_tokens(self, nbytes: int, cls: MessageClass, counted: bool) -> None:
        fut = self._loop.create_future()
        rid = next(self._seq)
        self._reservations[rid] = _Reservation(fut, counted)
        placeholder = QueuedMessage(
            "", b"", MessageClass(cls), reservation=rid, reserved_bytes=max(0, int(nbytes))
        )
        self._queue.push(placeholder, replace=False)
        self._idle.clear()
        self._wake.set()
        await fut

    async def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until everything queued has been sent (or dropped); False on timeout."""
        self._require_started()
        try:
            await asyncio.wait_for(self._idle.wait(), timeout_s)
            return True
        except TimeoutError:
            return False

    async def _sender(self) -> None:
        assert self._bucket is not None and self._session is not None
        bucket = self._bucket
        scale = float(getattr(self.clock, "scale", 1.0) or 1.0)
        while True:
            holding = self.holding
            msg = self._queue.peek(reservations_only=holding)
            if msg is None:
                if not len(self._queue):
                    self._idle.set()
                self._wake.clear()
                await self._wake.wait()
                continue
            now = self.clock.now()
            if msg.reservation is None and self.faults is not None and self.faults.cut_off(
                self.agent_id, now
            ):
                self._queue.remove(msg)
                self._stats.classes[msg.cls].dropped_fault += 1
                continue
            bucket.set_rate(self._rate(now), now)
            size_bits = 8.0 * msg.size_bytes
            wait = bucket.wait_time(size_bits, now)
            if wait > 0:
                self._wake.clear()
                try:
                    await asyncio.wait_for(
                        self._wake.wait(), min(wait / scale, self.options.max_wait_s)
                    )
                except TimeoutError:
                    pass
                continue
            self._queue.remove(msg)
            if msg.reservation is None:
                seq = next(self._seq)
                excluded = self._excluded(f"{msg.key}#{seq}", now)
                msg.attachment = encode_attachment(self.agent_id, msg.cls, seq, excluded)
            bucket.consume(8.0 * msg.size_bytes, now)
            if msg.reservation is not None:
                r = self._reservations.pop(msg.reservation, None)
                if r is not None and r.counted:
                    self._stats.reserved_bytes += msg.size_bytes
                if r is not None and not r.future.done():
                    r.future.set_result(None)
                continue
            self._put(msg)

    def _excluded(self, message_id: str, now: float) -> frozenset[str]:
        """Agents our fault rules say must not get this message (they discard it on receipt)."""
        if self.faults is None:
            return frozenset()
        known = (self._liveliness_alive | self._rule_agents) - {self.agent_id}
        return frozenset(
            a for a in known if self.faults.dropped(self.agent_id, a, message_id, now)
        )

    def _rate(self, now: float) -> float | None:
        rate = self.options.budget_bps
        if self.faults is not None:
            cap = self.faults.bandwidth_cap_bps(self.agent_id, now)
            if cap is not None:
                rate = cap if rate is None else min(rate, cap)
        return rate

    def _put(self, msg: QueuedMessage) -> None:
        try:
            self._session.put(
                msg.key,
                msg.payload,
                attachment=msg.attachment,
                priority=_ZENOH_PRIORITY[msg.cls],
                congestion_control=zenoh.CongestionControl.DROP,
                express=msg.cls == MessageClass.CONTROL,
            )
        except zenoh.ZError as err:
            self._log_once(f"put:{msg.key}", "put on %s failed: %s", msg.key, err)
            return
        c = self._stats.classes[msg.cls]
        c.sent_messages += 1
        c.sent_bytes += msg.size_bytes
        self._stats.count_kind(_key_kind(msg.key), msg.size_bytes)

    # ------------------------------------------------------------------ receiving
    def subscribe(self, key_expr: str, handler: SubscribeHandler) -> None:
        """Call ``handler(key, payload)`` on the loop for every remote sample on ``key_expr``."""
        self._require_started()
        self._check_key(key_expr)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: constant time only
            if sample.kind != zenoh.SampleKind.PUT:
                return
            att = decode_attachment(_bytes_or_none(sample.attachment))
            key = str(sample.key_expr)
            if self._rx_dropped(att, f"{key}#{att.seq}"):
                return
            self._hand_off(self._deliver, handler, key, sample.payload.to_bytes(), att.cls,
                           att.sender)

        self._entities.append(
            self._session.declare_subscriber(
                key_expr, _direct(on_sample), allowed_origin=zenoh.Locality.REMOTE
            )
        )

    def _rx_dropped(
        self, att: Attachment, message_id: str, cls: MessageClass | None = None
    ) -> bool:
        """Receive-side fault rules (ours, and the sender's exclusions); cheap and pure."""
        cls = cls if cls is not None else att.cls
        if self.agent_id in att.excluded:
            dropped = True
        elif self.faults is None:
            return False
        elif att.sender == UNKNOWN_SENDER:
            dropped = self.faults.cut_off(self.agent_id, self.clock.now())
        else:
            dropped = self.faults.dropped(att.sender, self.agent_id, message_id, self.clock.now())
        if dropped:
            self._stats.count_rx_drop(cls)
        return dropped

    def _hand_off(self, fn: Callable, *args: Any) -> bool:
        """From a Zenoh thread to the loop, bounded; False (and counted) when full or closed."""
        if self._closed:
            return False
        with self._pending_lock:
            if self._pending >= self.options.max_pending_rx:
                self._stats.rx_overflow += 1
                return False
            self._pending += 1
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed while Zenoh still delivers
            with self._pending_lock:
                self._pending -= 1
            return False
        return True

    def _done_pending(self) -> None:
        with self._pending_lock:
            self._pending -= 1

    def _deliver(
        self, handler: SubscribeHandler, key: str, payload: bytes, cls: MessageClass | None,
        sender: str = UNKNOWN_SENDER,
    ) -> None:
        self._done_pending()
        if self._closed:
            return
        if sender != UNKNOWN_SENDER:
            self._heard(sender)
        if cls is None:
            self._stats.rx_unclassified += 1
        else:
            c = self._stats.classes[cls]
            c.received_messages += 1
            c.received_bytes += len(key) + len(payload)
        self._call(handler, key, payload)

    def _call(self, fn: Callable, *args: Any) -> None:
        """Run a handler; a coroutine becomes a tracked task; errors are counted and logged."""
        try:
            result = fn(*args)
        except Exception as err:  # a bad handler must never kill the transport
            self._handler_error(fn, err)
            return
        if inspect.isawaitable(result):
            task = asyncio.ensure_future(result)
            self._handler_tasks.add(task)
            task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task) -> None:
        self._handler_tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self._handler_error(task, task.exception())

    def _handler_error(self, where: object, err: BaseException) -> None:
        self._stats.handler_errors += 1
        name = getattr(where, "__qualname__", None) or repr(where)
        self._log_once(f"handler:{name}:{type(err).__name__}", "handler %s failed: %r", name, err)

    # ------------------------------------------------------------------ queries
    def queryable(
        self,
        key_expr: str,
        handler: QueryHandler,
        cls: MessageClass = MessageClass.GRID,
        budgeted: bool = False,
    ) -> None:
        """Answer queries on ``key_expr`` with ``await handler(key, params)``'s replies.

        Reply bytes are always counted under ``cls`` (``reply_bytes``). With ``budgeted`` each
        reply also waits for its tokens in priority order like a published message of class
        ``cls``, so answering a large resync never starves this agent's CONTROL traffic nor
        exceeds its budget; the querier's ``get`` timeout must allow for that wait (resync's
        item queryables are budgeted). Unbudgeted (the default) suits answers a user or a test
        waits for (map, graph, digest polls): they go at once, counted but not charged.
        """
        self._require_started()
        self._check_key(key_expr)

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread
            att = decode_attachment(_bytes_or_none(query.attachment))
            key = str(query.key_expr)
            if self._rx_dropped(att, f"{key}?#{att.seq}", MessageClass(cls)) or not (
                self._hand_off(self._answer, handler, query, cls, budgeted,
                               att.sender == UNKNOWN_SENDER)
            ):
                self._stats.count_query_drop()
                query.drop()

        self._entities.append(self._session.declare_queryable(key_expr, _direct(on_query)))

    def _answer(
        self, handler: QueryHandler, query: zenoh.Query, cls: MessageClass, budgeted: bool,
        observer: bool = False,
    ) -> None:
        self._done_pending()
        if self._closed:
            query.drop()
            return
        task = self._loop.create_task(
            self._answer_async(handler, query, cls, budgeted, observer))
        self._handler_tasks.add(task)
        task.add_done_callback(self._handler_tasks.discard)

    async def _answer_async(
        self, handler: QueryHandler, query: zenoh.Query, cls: MessageClass, budgeted: bool,
        observer: bool = False,
    ) -> None:
        try:
            key = str(query.key_expr)
            params = dict(query.parameters)
            try:
                replies = await handler(key, params)
            except Exception as err:
                self._handler_error(handler, err)
                query.reply_err(f"{type(err).__name__}: {err}".encode())
                return
            counters = self._stats.classes[cls]
            for rkey, payload in replies or ():
                size = len(rkey) + len(payload) + 40  # attachment: a few dozen bytes
                if budgeted:
                    await self._wait_for_tokens(size, cls, counted=False)
                now = self.clock.now()
                if self._closed:
                    return
                if self.faults is not None and self.faults.cut_off(self.agent_id, now):
                    counters.dropped_fault += 1
                    continue
                seq = next(self._seq)
                att = encode_attachment(
                    self.agent_id, cls, seq, self._excluded(f"{rkey}!#{seq}", now)
                )
                try:
                    query.reply(rkey, bytes(payload), attachment=att)
                except zenoh.ZError as err:  # e.g. a reply key the query did not ask for
                    self._log_once(f"reply:{key}", "reply %s to %s failed: %s", rkey, key, err)
                    continue
                nbytes = len(rkey) + len(payload) + len(att)
                if observer:  # asked from outside the fleet: counted apart
                    self._stats.observer_reply_bytes += nbytes
                    self._stats.count_kind(f"observer:{_key_kind(rkey)}", nbytes)
                else:
                    counters.reply_bytes += nbytes
                    self._stats.count_kind(f"reply:{_key_kind(rkey)}", nbytes)
            self._stats.queries_answered += 1
        finally:
            query.drop()

    def _charge_debt(self, nbytes: int, now: float) -> None:
        """Charge bytes already sent (a query) without waiting; debt at most one bucket deep."""
        b = self._bucket
        b.set_rate(self._rate(now), now)
        allowed = b.tokens(now) + b.capacity_bits
        b.consume(min(8.0 * nbytes, max(0.0, allowed)), now)

    async def get(
        self,
        selector: str,
        timeout_s: float = 2.0,
        params: dict[str, str] | None = None,
    ) -> list[tuple[str, bytes]]:
        """Ask every matching queryable; returns ``[(key, payload), ...]`` of the good replies.

        ``timeout_s`` is wall seconds (network time, not simulated time). Replies from agents a
        fault rule separates from us are discarded; a cut-off agent gets nothing at once.
        """
        self._require_started()
        self._check_key(selector.split("?", 1)[0])
        if self.faults is not None and self.faults.cut_off(self.agent_id, self.clock.now()):
            return []
        if params:
            for k, v in params.items():
                if not k or any(ch in f"{k}{v}" for ch in ";=#") or "?" in k:
                    raise ValueError(f"query parameter {k!r}={v!r} must not hold ';', '=' or '#'")
            sep = ";" if "?" in selector else "?"
            selector += sep + ";".join(f"{k}={v}" for k, v in params.items())
        loop = self._loop
        done = loop.create_future()
        replies: list[tuple[str, bytes]] = []

        def collect(item: tuple[str, bytes, MessageClass | None]) -> None:
            key, payload, cls = item
            if cls is not None:
                c = self._stats.classes[cls]
                c.received_messages += 1
                c.received_bytes += len(key) + len(payload)
            replies.append((key, payload))

        def on_reply(reply: zenoh.Reply) -> None:  # Zenoh thread
            sample = reply.ok
            if sample is None:
                return
            att = decode_attachment(_bytes_or_none(sample.attachment))
            key = str(sample.key_expr)
            if self._rx_dropped(att, f"{key}!#{att.seq}"):
                return
            try:
                loop.call_soon_threadsafe(collect, (key, sample.payload.to_bytes(), att.cls))
            except RuntimeError:
                pass

        def on_done() -> None:  # Zenoh thread, after the last reply
            try:
                loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))
            except RuntimeError:
                pass

        self._stats.gets += 1
        seq = next(self._seq)
        key = selector.split("?", 1)[0]
        now = self.clock.now()
        att = encode_attachment(self.agent_id, None, seq, self._excluded(f"{key}?#{seq}", now))
        self._stats.query_bytes += len(selector) + len(att)
        self._stats.count_kind(f"query:{_key_kind(key)}", len(selector) + len(att))
        self._charge_debt(len(selector) + len(att), now)
        self._session.get(
            selector,
            zenoh.handlers.Callback(on_reply, on_done, indirect=False),
            timeout=timeout_s,
            consolidation=zenoh.ConsolidationMode.NONE,
            attachment=att,
        )
        try:
            await asyncio.wait_for(done, timeout_s + 1.0)
        except TimeoutError:
            pass
        # on_done was scheduled after every collect() call, so `replies` is complete here.
        return replies

    # ------------------------------------------------------------------ membership
    def on_membership(self, callback: MembershipCallback) -> None:
        """``callback(agent_id, alive)`` on joins and leaves; current members are reported now.

        An agent is a member when its liveliness token is visible *and* no fault rule separates
        it from us, so a fault-injected dropout reads exactly like a real one.
        """
        self._require_started()
        self._membership_cbs.append(callback)
        for agent in sorted(self._members):
            self._loop.call_soon(self._call, callback, agent, True)

    def members(self) -> set[str]:
        """Other agents currently reachable."""
        return set(self._members)

    @property
    def holding(self) -> bool:
        """True while messages are kept back because no other agent is reachable."""
        return self.options.hold_when_alone and not self._members

    def _on_liveliness_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        agent = str(sample.key_expr).rsplit("/", 1)[-1]
        if agent == self.agent_id or self._closed:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        try:
            self._loop.call_soon_threadsafe(self._liveliness_changed, agent, alive)
        except RuntimeError:
            pass

    def _liveliness_changed(self, agent: str, alive: bool) -> None:
        if alive:
            self._liveliness_alive.add(agent)
        else:
            self._liveliness_alive.discard(agent)
        self._update_members()

    def _heard(self, sender: str) -> None:
        """A sample from ``sender`` arrived: after a silence of ``rejoin_gap_s`` (and no
        leave/join in between, which membership reported already) tell the callbacks it is
        back, so catching up starts now rather than at the next periodic round. If nobody at
        all was heard for that long, it is this agent's own link that came back."""
        now = self.clock.now()
        last = self._last_heard.get(sender)
        any_last = self._last_heard_any
        self._last_heard[sender] = now
        self._last_heard_any = now
        gap = self.options.rejoin_gap_s
        if (gap is None or last is None or now - last < gap or sender not in self._members
                or self._joined_at.get(sender, -float("inf")) > last):
            return
        self.reheard += 1
        self.was_alone = any_last is None or now - any_last >= gap
        # If it is this agent that was cut off, every member is "back" at once, as when the
        # lease noticed the outage: each is told (resync then fetches each member's own
        # bucket from that member; told only of the one heard first, it would skip the
        # others' buckets expecting rounds with them that never come).
        back = sorted(self._members) if self.was_alone else [sender]
        for agent in back:
            self._joined_at[agent] = now
            for cb in self._membership_cbs:
                self._call(cb, agent, True)

    def _update_members(self) -> None:
        if self._closed:
            return
        now = self.clock.now()
        reachable = {
            a
            for a in self._liveliness_alive
            if self.faults is None or self.faults.reachable(self.agent_id, a, now)
        }
        joined, left = reachable - self._members, self._members - reachable
        self.was_alone = not self._members
        self._members = reachable
        for agent in joined:
            self._joined_at[agent] = now
        if joined and self._wake is not None:
            self._wake.set()  # held messages may go now
        for agent in sorted(left):
            for cb in self._membership_cbs:
                self._call(cb, agent, False)
        for agent in sorted(joined):
            for cb in self._membership_cbs:
                self._call(cb, agent, True)

    async def _fault_watch(self) -> None:
        while True:
            await asyncio.sleep(self.options.membership_poll_s)
            self._update_members()
            self._wake.set()  # a cap or link window may have changed what the sender may do

    # ------------------------------------------------------------------ reporting
    def last_heard(self) -> dict[str, float]:
        """Clock time of the last sample heard from each other agent."""
        return dict(self._last_heard)

    def stats(self) -> dict:
        """Counters per class and totals; rates per second of the shared clock since start."""
        elapsed = self.clock.now() - self._started_at if self._session is not None else 0.0
        d = self._stats.as_dict(elapsed)
        d["agent"] = self.agent_id
        d["holding"] = self.holding
        d["reheard"] = self.reheard
        for c in MessageClass:
            d["classes"][c.name]["queued"] = self._queue.depth(c)
        return d

    # ------------------------------------------------------------------ helpers
    def _require_started(self) -> None:
        if self._session is None:
            raise RuntimeError("transport not started: await transport.start() first")
        if self._closed:
            raise RuntimeError("transport is closed")

    def _check_key(self, key: str) -> None:
        if not isinstance(key, str) or not key.startswith(self.prefix):
            raise ValueError(
                f"key {key!r} is outside this fleet's key-space (must start with {self.prefix!r})"
            )

    def _log_once(self, tag: str, fmt: str, *args: Any) -> None:
        if tag not in self._logged_errors:
            self._logged_errors.add(tag)
            log.warning(fmt + " (further occurrences only counted)", *args)


def _key_kind(key: str) -> str:
    """What a key names, for the per-kind counters (``other`` for keys outside the key-space,
    e.g. a wildcard selector)."""
    try:
        return keys.parse(key).kind.value
    except Exception:
        parts = key.split("/")
        return parts[2] if len(parts) > 2 else "other"


def _direct(fn: Callable) -> zenoh.handlers.Callback:
    """Run ``fn`` on Zenoh's own thread (our callbacks are constant-time hand-offs).

    The default "indirect" callbacks get a Python thread of their own, which keeps the
    interpreter from exiting while a session is open; direct ones do not.
    """
    return zenoh.handlers.Callback(fn, indirect=False)


def _bytes_or_none(z: zenoh.ZBytes | None) -> bytes | None:
    return z.to_bytes() if z is not None else None
