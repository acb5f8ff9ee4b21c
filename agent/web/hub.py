"""The websocket push hub: every open page gets each change as it happens, never polls.

Messages are JSON objects with a ``type``: ``hello``, ``tiles`` (changed map tiles), ``graph``,
``robots``, ``agents``, ``faults``. Each page has an outbox keyed by what a message is about
(one slot per state type, one per map tile): a newer message replaces a queued older one for
the same slot, so a slow page gets the latest of everything and the memory a page can hold up
is bounded by the number of slots, not by how long it is slow.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import OrderedDict
from typing import Any

from aiohttp import WSMsgType, web

log = logging.getLogger(__name__)

#: most pages served at once; one more is refused (503)
MAX_CLIENTS = 16


class Outbox:
    """Pending messages of one page, newest per slot, sent in the order slots were first
    filled."""

    def __init__(self) -> None:
        self.slots: OrderedDict[str, str] = OrderedDict()
        self.ready = asyncio.Event()

    def put(self, slot: str, text: str) -> None:
        self.slots[slot] = text
        self.ready.set()

    def take(self) -> list[str]:
        out = list(self.slots.values())
        self.slots.clear()
        self.ready.clear()
        return out


class Hub:
    """Open pages and what to send them."""

    def __init__(self, hello: dict[str, Any]) -> None:
        self.hello = hello
        self.clients: dict[web.WebSocketResponse, Outbox] = {}
        self.sent_messages = 0
        self.sent_bytes = 0
        self.cpu_s = 0.0
        """CPU seconds spent sending (framing and writing each message)."""
        self.on_join = None  # callable(outbox): fill a new page's outbox with the current state

    @property
    def watched(self) -> bool:
        return bool(self.clients)

    def publish(self, slot: str, message: dict[str, Any]) -> None:
        """Queue ``message`` for every page under ``slot`` (replacing what is queued there)."""
        if not self.clients:
            return
        text = json.dumps(message, separators=(",", ":"))
        for box in self.clients.values():
            box.put(slot, text)

    async def handle(self, request: web.Request) -> web.StreamResponse:
        """``GET /ws``: the page's push channel. Anything the page sends is ignored (it has
        nothing to say; actions go through the JSON API)."""
        if len(self.clients) >= MAX_CLIENTS:
            raise web.HTTPServiceUnavailable(text=f"at most {MAX_CLIENTS} pages at once")
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=4096)
        await ws.prepare(request)
        box = Outbox()
        self.clients[ws] = box
        box.put("hello", json.dumps({**self.hello, "type": "hello", "server_time": time.time()}))
        if self.on_join is not None:
            self.on_join(box)
        sender = asyncio.create_task(self._send(ws, box))
        try:
            async for msg in ws:
                if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        finally:
            self.clients.pop(ws, None)
            sender.cancel()
            try:
                await sender
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - closing anyway
                pass
        return ws

    async def _send(self, ws: web.WebSocketResponse, box: Outbox) -> None:
        while not ws.closed:
            await box.ready.wait()
            for text in box.take():
                t0 = time.thread_time()
                try:
                    await ws.send_str(text)
                except (ConnectionError, RuntimeError):
                    return
                finally:
                    self.cpu_s += time.thread_time() - t0
                self.sent_messages += 1
                self.sent_bytes += len(text)

    async def close(self) -> None:
        for ws in list(self.clients):
            await ws.close()
        self.clients.clear()
