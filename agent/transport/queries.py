"""Queryables and gets over a transport's session: replies counted per class and, when
budgeted, waiting their turn in the outbox; fault rules applied to queries and replies alike
(docs/transport.md, "Queries").
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

import zenoh

from agent.transport.budget import MessageClass
from agent.transport.wire import (
    UNKNOWN_SENDER,
    bytes_or_none,
    decode_attachment,
    direct,
    encode_attachment,
    key_kind,
)

if TYPE_CHECKING:
    from agent.transport.session import QueryHandler, Transport

WAIT_PARAM = "wait"
"""Query parameter: wall seconds the asker waits for the answer (every ``get`` sends it)."""


class Queries:
    """The query side of one :class:`~agent.transport.session.Transport` (started, open)."""

    def __init__(self, transport: Transport) -> None:
        self.t = transport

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

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread
            att = decode_attachment(bytes_or_none(query.attachment))
            key = str(query.key_expr)
            if self.t._rx_dropped(att, f"{key}?#{att.seq}", MessageClass(cls)) or not (
                self.t._hand_off(self._answer, handler, query, cls, budgeted,
                                 att.sender == UNKNOWN_SENDER)
            ):
                self.t._stats.count_query_drop()
                query.drop()

        self.t._declare(lambda s: s.declare_queryable(key_expr, direct(on_query)))

    def _answer(
        self, handler: QueryHandler, query: zenoh.Query, cls: MessageClass, budgeted: bool,
        observer: bool = False,
    ) -> None:
        self.t._done_pending()
        if self.t._closed:
            query.drop()
            return
        task = self.t._loop.create_task(
            self._answer_async(handler, query, cls, budgeted, observer))
        self.t._handler_tasks.add(task)
        task.add_done_callback(self.t._handler_tasks.discard)

    def _reply_deadline(self, params: dict[str, str], arrived: float) -> float:
        """Loop time after which a budgeted reply is not worth its bytes: the asker's ``wait``
        (wall s it waits, sent by every ``get``) or ``max_reply_wait_s``, the smaller."""
        limit = self.t.options.max_reply_wait_s
        try:
            asked = float(params.get(WAIT_PARAM, "inf"))
        except ValueError:
            asked = limit
        if not asked >= 0:  # NaN or negative: the option's bound
            asked = limit
        return arrived + min(limit, asked)

    async def _answer_async(
        self, handler: QueryHandler, query: zenoh.Query, cls: MessageClass, budgeted: bool,
        observer: bool = False,
    ) -> None:
        arrived = self.t._loop.time()
        try:
            key = str(query.key_expr)
            params = dict(query.parameters)
            deadline = self._reply_deadline(params, arrived)
            try:
                replies = await handler(key, params)
            except Exception as err:
                self.t._handler_error(handler, err)
                query.reply_err(f"{type(err).__name__}: {err}".encode())
                return
            counters = self.t._stats.classes[cls]
            for rkey, payload, *encoding in replies or ():
                size = len(rkey) + len(payload) + 40  # attachment: a few dozen bytes
                if budgeted:
                    left = deadline - self.t._loop.time()
                    try:
                        if left <= 0:
                            raise TimeoutError
                        await asyncio.wait_for(
                            self.t._outbox.wait_for_tokens(size, cls, counted=False), left)
                    except TimeoutError:
                        # the asker has given up: its budget is not spent on it (the rest of
                        # this answer neither)
                        self.t._stats.replies_abandoned += 1
                        return
                now = self.t.clock.now()
                if self.t._closed:
                    return
                if self.t.faults is not None and self.t.faults.cut_off(self.t.agent_id, now):
                    counters.dropped_fault += 1
                    continue
                seq = next(self.t._seq)
                att = encode_attachment(
                    self.t.agent_id, cls, seq, self.t._excluded(f"{rkey}!#{seq}", now)
                )
                try:
                    query.reply(rkey, bytes(payload), attachment=att,
                                encoding=encoding[0] if encoding else None)
                except zenoh.ZError as err:  # e.g. a reply key the query did not ask for
                    self.t._log_once(f"reply:{key}", "reply %s to %s failed: %s", rkey, key, err)
                    continue
                nbytes = len(rkey) + len(payload) + len(att)
                if observer:  # asked from outside the fleet: counted apart
                    self.t._stats.observer_reply_bytes += nbytes
                    self.t._stats.count_kind(f"observer:{key_kind(rkey)}", nbytes)
                else:
                    counters.reply_bytes += nbytes
                    self.t._stats.count_kind(f"reply:{key_kind(rkey)}", nbytes)
            self.t._stats.queries_answered += 1
        finally:
            query.drop()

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
        if self.t._reopening or (self.t.faults is not None
                                 and self.t.faults.cut_off(self.t.agent_id, self.t.clock.now())):
            return []  # no session to ask through (being replaced), or cut off
        for k, v in (params or {}).items():
            if not k or any(ch in f"{k}{v}" for ch in ";=#") or "?" in k:
                raise ValueError(f"query parameter {k!r}={v!r} must not hold ';', '=' or '#'")
        params = {**(params or {}), WAIT_PARAM: f"{timeout_s:g}"}
        sep = ";" if "?" in selector else "?"
        selector += sep + ";".join(f"{k}={v}" for k, v in params.items())
        loop = self.t._loop
        done = loop.create_future()
        replies: list[tuple[str, bytes]] = []

        def collect(item: tuple[str, bytes, MessageClass | None]) -> None:
            key, payload, cls = item
            if cls is not None:
                c = self.t._stats.classes[cls]
                c.received_messages += 1
                c.received_bytes += len(key) + len(payload)
            replies.append((key, payload))

        def on_reply(reply: zenoh.Reply) -> None:  # Zenoh thread
            sample = reply.ok
            if sample is None:
                return
            att = decode_attachment(bytes_or_none(sample.attachment))
            key = str(sample.key_expr)
            if self.t._rx_dropped(att, f"{key}!#{att.seq}"):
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

        self.t._stats.gets += 1
        seq = next(self.t._seq)
        key = selector.split("?", 1)[0]
        now = self.t.clock.now()
        att = encode_attachment(self.t.agent_id, None, seq, self.t._excluded(f"{key}?#{seq}", now))
        self.t._stats.query_bytes += len(selector) + len(att)
        self.t._stats.count_kind(f"query:{key_kind(key)}", len(selector) + len(att))
        self.t._outbox.charge_debt(len(selector) + len(att), now)
        self.t._session.get(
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

