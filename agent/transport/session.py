"""One agent's Zenoh session: publish, subscribe, query, membership (docs/transport.md).

ONE session per agent. Zenoh calls our callbacks on its own threads; they do constant-time
work only (parse the attachment, apply receive-side fault rules) and hand the sample to the
asyncio loop, bounded (beyond ``max_pending_rx`` a sample is dropped and counted; resync
recovers it). What is sent goes through the :class:`~agent.transport.outbox.Outbox` (budget,
priorities, holding while alone); queries through :class:`~agent.transport.queries.Queries`;
who is reachable is :class:`~agent.transport.membership.Membership` (liveliness and fault
reachability, so a fault-injected dropout reads like a real one). Keys must lie in the fleet's
key-space (``Transport.prefix``). All public methods are called on the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import threading
from collections.abc import Awaitable, Callable
from itertools import count
from typing import Any

import zenoh

from agent.clock import Clock, RealClock
from agent.transport.budget import MessageClass, QueuedMessage
from agent.transport.faults import FaultPlan
from agent.transport.framing import ZENOH_PRIORITY as _ZENOH_PRIORITY
from agent.transport.framing import Frames
from agent.transport.membership import Membership
from agent.transport.options import TransportOptions
from agent.transport.outbox import Outbox
from agent.transport.queries import Queries
from agent.transport.stats import TransportStats
from agent.transport.wire import (
    UNKNOWN_SENDER,
    Attachment,
    bytes_or_none,
    decode_attachment,
    direct,
    encode_attachment,
    key_kind,
)

log = logging.getLogger(__name__)

SubscribeHandler = Callable[[str, bytes], Any]
"""``handler(key, payload)``; may be a plain function or a coroutine function."""
QueryHandler = Callable[[str, dict[str, str]], Awaitable[list[tuple[str, bytes]]]]
"""``async handler(key, params) -> [(reply_key, payload), ...]``; ``key`` is the query's key
expression (it may hold wildcards), each ``reply_key`` a concrete key it matches. A reply may
carry a third item, its Zenoh encoding (``"image/png"``); without it the reply is plain bytes."""
MembershipCallback = Callable[[str, bool], Any]


class TransportError(RuntimeError):
    """The session could not be opened (port in use, no router reachable...); says which."""


class Transport:
    """The agent's one Zenoh session (see the module docstring)."""

    def __init__(
        self,
        options: TransportOptions,
        fleet: str,
        agent_id: str,
        clock: Clock | None = None,
        faults: FaultPlan | None = None,
        signer: Callable[[], Callable[[bytes], bytes] | None] | None = None,
    ) -> None:  # signer(): the envelope signer now (it may rotate), for frames; None: unsigned
        for what, v in (("fleet", fleet), ("agent_id", agent_id)):
            if not v or any(ch in v for ch in "/*$?#; \t\n"):
                raise ValueError(f"{what} {v!r} must be a non-empty Zenoh key chunk")
        self.options = options
        self.fleet = fleet
        self.agent_id = agent_id
        self.prefix = f"magicmap/{fleet}/"
        self.clock: Clock = clock if clock is not None else RealClock()
        self.faults = faults if faults is not None and not faults.empty else None
        self._rule_agents = self.faults.agents() if self.faults is not None else set()
        self._stats = TransportStats()
        self._seq = count()
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self._declare_fns: list[Callable[[zenoh.Session], Any]] = []  # to re-declare them
        self._reopening = False
        self._token: Any = None
        self._tasks: list[asyncio.Task] = []
        self._handler_tasks: set[asyncio.Task] = set()
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._closed = False
        self._started_at = 0.0
        self.membership = Membership(agent_id, self.faults, options.rejoin_gap_s)
        self._queries = Queries(self)
        self._subs: list[tuple[zenoh.KeyExpr, SubscribeHandler]] = []
        self._frames = Frames(self, signer or (lambda: None))
        self._outbox = Outbox(options, agent_id, self.clock, self._stats, self.faults,
                              next_seq=lambda: next(self._seq), put=self._put,
                              excluded=self._excluded, holding=lambda: self.holding,
                              copies=lambda: max(1, len(self.membership.members)),
                              put_frame=lambda msgs: self._frames.put(msgs))
        self._membership_cbs: list[MembershipCallback] = []
        self._logged_errors: set[str] = set()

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
        now = self.clock.now()
        self._started_at = now
        self._outbox.start(self._loop, now)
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
        self._declare(lambda s: s.liveliness().declare_subscriber(
            self.prefix + "agents/*", direct(self._on_liveliness_sample), history=True))
        # Announce this agent only once the caller has declared what it declares right after
        # start() (subscribers, queryables): Zenoh keeps declarations in order on each link, so
        # a peer that sees our token already routes to our subscribers, and a peer holding
        # messages for us (see hold_when_alone) does not flush them into the void.
        self._loop.call_soon(self._announce)
        sender = self._loop.create_task(self._outbox.run(), name="transport-sender")
        sender.add_done_callback(self._sender_ended)
        self._tasks.append(sender)
        if self.faults is not None:
            self._tasks.append(self._loop.create_task(self._fault_watch(), name="transport-faults"))

    def _sender_ended(self, task: asyncio.Task) -> None:
        """The sender never ends before ``close``: if it does, say so loudly (nothing would be
        sent again, and every budgeted reply would wait for ever)."""
        if not task.cancelled() and task.exception() is not None:
            log.error("%s: the transport's sender stopped: %r", self.agent_id, task.exception(),
                      exc_info=task.exception())

    def _declare(self, fn: Callable[[zenoh.Session], Any]) -> None:
        """Declare an entity now (``fn(session)``) and again on each :meth:`reopen`."""
        self._declare_fns.append(fn)
        self._entities.append(fn(self._session))

    async def reopen(self, options: TransportOptions) -> None:
        """Replace the Zenoh session by one opened with ``options`` (a new roster's ACL and
        certificates), with every subscriber, queryable and the liveliness token declared
        again; the agent keeps running. Sending is held meanwhile (the outbox keeps what is
        queued); samples and queries that arrive between the two sessions are missed, as on
        any link outage, and resync brings what they carried. Raises :class:`TransportError`
        when the new session cannot be opened (the agent is then without a session: the
        caller decides, as at start)."""
        self._require_started()
        self._reopening = True
        try:
            await self._close_session()
            self.options = options
            try:
                self._session = await asyncio.to_thread(zenoh.open, options.zenoh_config())
            except zenoh.ZError as err:
                raise TransportError(f"agent {self.agent_id}: cannot reopen the Zenoh session: "
                                     f"{str(err).split(' at /', 1)[0]}") from None
            self._entities = [fn(self._session) for fn in self._declare_fns]
            self._announce()
        finally:
            self._reopening = False
            self._outbox.wake()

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
        if self._session is not None and not self.holding:
            self._outbox.send_frame()  # what waits for a frame goes now
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
        self._outbox.cancel_reservations()
        pending = list(self._handler_tasks)
        for t in pending:
            t.cancel()
        for t in pending:  # their `finally` finalises open queries before the session goes
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._session is not None:
            await self._close_session()

    async def _close_session(self) -> None:
        """Withdraw the liveliness token and every declared entity, then close the session
        (in a thread: Zenoh's calls block); the transport holds neither token nor entities
        after."""
        session, token, entities = self._session, self._token, self._entities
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
        self._outbox.push(msg, replace=replace)

    async def reserve(self, nbytes: int, cls: MessageClass = MessageClass.GRID) -> None:
        """Wait until ``nbytes`` of budget is ours, in priority order, and spend it.

        For bytes this agent sends by other means than ``publish`` (the transport uses it for
        query replies); counted in ``stats()["reserved_bytes"]``.
        """
        self._require_started()
        await self._outbox.wait_for_tokens(nbytes, cls, counted=True)

    async def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until everything queued has been sent (or dropped); False on timeout."""
        self._require_started()
        return await self._outbox.flush(timeout_s)

    def _excluded(self, message_id: str, now: float) -> frozenset[str]:
        """Agents our fault rules say must not get this message (they discard it on receipt)."""
        if self.faults is None:
            return frozenset()
        known = (self.membership.announced | self._rule_agents) - {self.agent_id}
        return frozenset(
            a for a in known if self.faults.dropped(self.agent_id, a, message_id, now)
        )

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
        self._stats.count_kind(key_kind(msg.key), msg.size_bytes)

    # ------------------------------------------------------------------ receiving
    def subscribe(self, key_expr: str, handler: SubscribeHandler) -> None:
        """Call ``handler(key, payload)`` on the loop for every remote sample on ``key_expr``,
        and for every envelope under it that arrives in a frame (``protocol.frames``)."""
        self._require_started()
        self._check_key(key_expr)
        if not self._subs:  # one subscriber for every frame, its envelopes handed out below
            self._declare(lambda s: s.declare_subscriber(self._frames.prefix + "*", direct(
                self._frames.on_sample), allowed_origin=zenoh.Locality.REMOTE))
        self._subs.append((zenoh.KeyExpr(key_expr), handler))

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: constant time only
            if sample.kind != zenoh.SampleKind.PUT:
                return
            att = decode_attachment(bytes_or_none(sample.attachment))
            key = str(sample.key_expr)
            if key.startswith(self._frames.prefix) or self._rx_dropped(att, f"{key}#{att.seq}"):
                return
            self._hand_off(self._deliver, handler, key, sample.payload.to_bytes(), att.cls,
                           att.sender)

        self._declare(lambda s: s.declare_subscriber(
            key_expr, direct(on_sample), allowed_origin=zenoh.Locality.REMOTE))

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
            self._report(self.membership.heard(sender, self.clock.now()), True)
        self._count_received(cls, key, payload)
        self._call(handler, key, payload)

    def _count_received(self, cls: MessageClass | None, key: str, payload: bytes) -> None:
        """One received message in its class's counters (``rx_unclassified`` without one)."""
        if cls is None:
            self._stats.rx_unclassified += 1
        else:
            c = self._stats.classes[cls]
            c.received_messages += 1
            c.received_bytes += len(key) + len(payload)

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
    def queryable(self, key_expr: str, handler: QueryHandler,
                  cls: MessageClass = MessageClass.GRID, budgeted: bool = False) -> None:
        """Answer queries on ``key_expr`` (see :meth:`Queries.queryable`)."""
        self._require_started()
        self._check_key(key_expr)
        self._queries.queryable(key_expr, handler, cls, budgeted)

    async def get(self, selector: str, timeout_s: float = 2.0,
                  params: dict[str, str] | None = None) -> list[tuple[str, bytes]]:
        """Ask every matching queryable (see :meth:`Queries.get`)."""
        self._require_started()
        self._check_key(selector.split("?", 1)[0])
        return await self._queries.get(selector, timeout_s, params)

    # ------------------------------------------------------------------ membership
    def on_membership(self, callback: MembershipCallback) -> None:
        """``callback(agent_id, alive)`` on joins and leaves; current members are reported now.

        An agent is a member when its liveliness token is visible *and* no fault rule separates
        it from us, so a fault-injected dropout reads exactly like a real one.
        """
        self._require_started()
        self._membership_cbs.append(callback)
        for agent in sorted(self.membership.members):
            self._loop.call_soon(self._call, callback, agent, True)

    def members(self) -> set[str]:
        """Other agents currently reachable."""
        return set(self.membership.members)

    @property
    def was_alone(self) -> bool:
        """Inside a membership callback: had this agent no reachable peer before this change?
        (A join seen by an agent that was alone means *it* is the one coming back.)"""
        return self.membership.was_alone

    @property
    def reheard(self) -> int:
        """Members reported as rejoining because they were heard again after a silence."""
        return self.membership.reheard

    @property
    def holding(self) -> bool:
        """True while messages are kept back: no other agent is reachable, or the session
        is being replaced (:meth:`reopen`)."""
        return self._reopening or (self.options.hold_when_alone
                                   and not self.membership.members)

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
        self.membership.liveliness(agent, alive)
        self._update_members()

    def _report(self, agents: list[str], alive: bool) -> None:
        for agent in agents:
            for cb in self._membership_cbs:
                self._call(cb, agent, alive)

    def _update_members(self) -> None:
        if self._closed:
            return
        left, joined = self.membership.update(self.clock.now())
        if joined:
            self._outbox.wake()  # held messages may go now
        self._report(left, False)
        self._report(joined, True)

    async def _fault_watch(self) -> None:
        while True:
            await asyncio.sleep(self.options.membership_poll_s)
            self._update_members()
            self._outbox.wake()  # a cap or link window may have changed what the sender may do

    # ------------------------------------------------------------------ reporting
    def last_heard(self) -> dict[str, float]:
        """Clock time of the last sample heard from each other agent."""
        return self.membership.last_heard()

    def stats(self) -> dict:
        """Counters per class and totals; rates per second of the shared clock since start."""
        elapsed = self.clock.now() - self._started_at if self._session is not None else 0.0
        d = self._stats.as_dict(elapsed)
        d["agent"] = self.agent_id
        d["holding"] = self.holding
        d["reheard"] = self.reheard
        for c in MessageClass:
            d["classes"][c.name]["queued"] = self._outbox.queue.depth(c)
        d["sender"] = self._outbox.state()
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
