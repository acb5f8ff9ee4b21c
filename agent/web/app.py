"""The console inside an agent: the aiohttp app and its routes, and what ties the agent's
events to the push hub.

The agent calls three hooks (and nothing else of this package): :meth:`Console.start` once
its transport is up, :meth:`Console.map_rebuilt` after each global-map rebuild and
:meth:`Console.applied` for each message it applies. Everything else runs in the console's
own task on the agent's event loop, reading the agent's state there (so no locks): the graph
view when the graph changed, robots at most once a second, each agent's figures every
2 s, fault rules as they switch on and off. Map tiles are cut and encoded in a worker
thread. While no page is open the console does no work beyond keeping robot pose samples.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aiohttp import web

from agent.web import api
from agent.web.hub import Hub, Outbox
from agent.web.state import Robots, fault_view, graph_view, link_state
from agent.web.status import StatusProbe
from agent.web.tiles import TileDiff, TileDiffer

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "[::1]"}


@dataclass(frozen=True, slots=True)
class ConsoleOptions:
    tick_s: float = 0.25
    """Wall seconds between the console's looks at the agent's state."""
    graph_min_s: float = 1.0
    """Least wall seconds between two graph pushes."""
    robots_min_s: float = 1.0
    """Least wall seconds between two pushes of the robots' poses (a robot sends one a
    second of its clock)."""
    paths_min_s: float = 3.0
    """Least wall seconds between two pushes of the robots' paths (their poses go at
    ``robots_min_s``): a path is most of a robots message and changes little in 3 s."""
    agents_s: float = 2.0
    """Wall seconds between two pushes of every agent's figures (most of the console's CPU
    that does not scale with the map: it is paid every second a page is open)."""
    rebuild_s: float = 5.0
    """While a page is open on an agent that rebuilds its map only when asked
    (``cycle.map_rate_hz = 0``), ask for a rebuild this often (wall seconds)."""
    status_period_s: float = 5.0
    """Wall seconds between asking each other agent for its figures (``agents/<id>/status``)."""


def load_token(cfg) -> tuple[str, Path]:
    """The operator's token from ``web.token_file``, or a fresh one written beside the store
    (``<store>.web-token``, mode 0600)."""
    path = cfg.web.token_file
    if path is not None:
        try:
            token = Path(path).read_text(encoding="utf-8").strip()
        except OSError as err:
            raise ValueError(f"web.token_file {path}: cannot read the operator token: "
                             f"{err.strerror or err}") from None
        if len(token) < 16:
            raise ValueError(f"{path}: the operator token must be at least 16 characters")
        return token, Path(path)
    path = Path(cfg.store.path).with_suffix(".web-token")
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, path


class Console:
    """One agent's console: HTTP server, push hub, and the views it pushes."""

    def __init__(self, agent, options: ConsoleOptions | None = None) -> None:
        self.agent = agent
        self.options = options or ConsoleOptions(status_period_s=agent.cfg.web.status_period_s)
        self.host, self.port = agent.cfg.web.host_port()
        self.allow_remote = agent.cfg.web.allow_remote
        self.token, self.token_path = load_token(agent.cfg)
        self.hub = Hub({"agent": agent.id, "fleet": agent.fleet, "master": agent.is_master,
                        "role": agent.cfg.agent.role})
        self.hub.on_join = self._fill
        self.robots = Robots()
        self.probe = StatusProbe(agent)
        self.differ = TileDiffer()
        self.tiles: dict[tuple[int, int], dict[str, Any]] = {}
        self.map_info: dict[str, Any] | None = None
        self.remote: dict[str, dict[str, Any]] = {}
        self._seen: set[str] = set()  # every other agent the console has known of
        self.cpu_parts: dict[str, float] = {}
        """CPU seconds by part: ``tiles`` (worker), ``graph``, ``robots``, ``agents`` (the
        console's task), ``http`` (handlers); the hub's sends are ``hub.cpu_s``."""
        self._pending_map = None
        self._map_busy = False
        self._graph_version = -1
        self._switches = 0
        self._robots_dirty = False
        self._last: dict[str, float] = {}
        self._faults_text = ""
        self._runner: web.AppRunner | None = None
        self._task: asyncio.Task | None = None
        self._status_task: asyncio.Task | None = None

    @property
    def cpu_s(self) -> float:
        """CPU seconds the console spent: its task, its HTTP handlers, the tile worker and the
        hub's sends (timed with ``time.thread_time`` around each)."""
        return sum(self.cpu_parts.values()) + self.hub.cpu_s

    @contextlib.contextmanager
    def _timed(self, part: str):
        t0 = time.thread_time()
        try:
            yield
        finally:
            self.cpu_parts[part] = self.cpu_parts.get(part, 0.0) + time.thread_time() - t0

    # --- lifecycle ---------------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(client_max_size=api.MAX_BODY_BYTES,
                              middlewares=[self._guard])
        r = app.router
        r.add_get("/", self._index)
        r.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
        r.add_get("/ws", self.hub.handle)
        r.add_get("/api/state", self._state)
        r.add_get("/api/operator/constraints", self._list_constraints)
        r.add_post("/api/operator/constraints", self._add_constraint)
        r.add_post("/api/operator/constraints/{cid}/{action}", self._switch)
        r.add_get("/api/operator/map.png", self._map_png)
        r.add_get("/api/operator/map.pgm", self._map_pgm)
        r.add_get("/api/operator/map.yaml", self._map_yaml)
        return app

    async def start(self) -> None:
        self._runner = web.AppRunner(self.app(), access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        await site.start()
        self.run_updates()
        log.info("%s: operator's console on http://%s:%d/ (token in %s)", self.agent.id,
                 self.host, self.port, self.token_path)

    def run_updates(self) -> None:
        """Start the console's own task (pushing to open pages); :meth:`start` calls it."""
        if self._task is None:
            self._task = asyncio.create_task(self._loop(), name="web-console")

    async def close(self) -> None:
        for t in (self._task, self._status_task):
            if t is not None:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
        await self.hub.close()
        if self._runner is not None:
            await self._runner.cleanup()

    # --- hooks the agent calls ---------------------------------------------------------------

    def map_rebuilt(self, gmap) -> None:
        """The agent rebuilt its global map: cut the changed tiles (in a worker thread) and
        push them, stamped with this moment. While no page is open the map is only kept, and
        cut when a page opens."""
        self._pending_map = (gmap, time.time(), not self.hub.watched)
        if self.hub.watched:
            self._cut_pending()

    def _cut_pending(self) -> None:
        if self._pending_map is not None and not self._map_busy:
            self._map_busy = True
            asyncio.get_running_loop().create_task(self._cut_tiles())

    def applied(self, body) -> None:
        """The agent applied ``body`` (received, replayed or its own)."""
        from protocol.messages import RobotPose

        if isinstance(body, RobotPose):
            self.robots.add(body.robot, body.submap_seq, body.pose, body.stamp)
            self._robots_dirty = True

    # --- map tiles ---------------------------------------------------------------------------

    async def _cut_tiles(self) -> None:
        try:
            while self._pending_map is not None:
                gmap, stamp, unwatched = self._pending_map
                self._pending_map = None
                diff, cpu = await asyncio.to_thread(self._diff, gmap, stamp,
                                                    asyncio.get_running_loop(), unwatched)
                self.cpu_parts["tiles"] = self.cpu_parts.get("tiles", 0.0) + cpu
                self._push_map(diff, gmap, stamp)
        except Exception as err:  # noqa: BLE001 - the console must never take the agent down
            log.warning("%s: console map tiles failed: %r", self.agent.id, err)
        finally:
            self._map_busy = False

    def _diff(self, gmap, stamp: float, loop, replay: bool = False) -> tuple[TileDiff, float]:
        """(worker thread) Cut the map; each changed tile goes to the loop as soon as it is
        encoded, so the first reaches the page before the last is made. ``replay``: the map
        was rebuilt while no page was open (not news: no latency to measure)."""
        t0 = time.thread_time()
        res, size = float(gmap.resolution), self.differ.options.size

        def send(t) -> None:
            msg = {"type": "tile", "x": t.x, "y": t.y, "stamp": stamp, "resolution": res,
                   "size": size, "png": base64.b64encode(t.png).decode("ascii")}
            if replay:
                msg["replay"] = True
            loop.call_soon_threadsafe(self._push_tile, msg)

        diff = self.differ.diff(gmap, on_tile=send)
        return diff, time.thread_time() - t0

    def _push_tile(self, msg: dict[str, Any]) -> None:
        self.tiles[(msg["x"], msg["y"])] = msg
        self.hub.publish(f"tile:{msg['x']}:{msg['y']}", msg)

    def _push_map(self, diff: TileDiff, gmap, stamp: float) -> None:
        x0, y0, x1, y1 = gmap.bounds()
        self.map_info = {"type": "map", "stamp": stamp, "resolution": diff.resolution,
                         "size": diff.size, "bounds": [x0, y0, x1, y1],
                         "changed": len(diff.changed), "tiles": len(self.differ.hashes)}
        self.map_info["cut_s"] = time.time() - stamp  # rebuild done -> every tile sent off
        self.hub.publish("map", self.map_info)
        for x, y in diff.removed:
            self.tiles.pop((x, y), None)
            self.hub.publish(f"tile:{x}:{y}", {"type": "tile", "x": x, "y": y, "stamp": stamp,
                                                "png": None})

    # --- the console's own task --------------------------------------------------------------

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(self.options.tick_s)
            if not self.hub.watched:
                continue
            try:
                self._tick()
            except Exception as err:  # noqa: BLE001 - never take the agent down
                log.warning("%s: console update failed: %r", self.agent.id, err)

    def _due(self, what: str, period: float) -> bool:
        now = time.monotonic()
        if now - self._last.get(what, -1e18) >= period:
            self._last[what] = now
            return True
        return False

    def _tick(self) -> None:
        a, o = self.agent, self.options
        g = a.graph
        changed = g.version != self._graph_version or len(g.switches) != self._switches
        if changed and self._due("graph", o.graph_min_s):
            with self._timed("graph"):
                self._graph_version, self._switches = g.version, len(g.switches)
                self.hub.publish("graph", {"type": "graph", **graph_view(g)})
                self._robots_dirty = True  # paths follow their submaps
        if self._robots_dirty and self._due("robots", o.robots_min_s):
            with self._timed("robots"):
                self._robots_dirty = False
                paths = self._due("paths", o.paths_min_s)
                self.hub.publish("robots", {"type": "robots",
                                            "robots": self.robots.view(g, paths=paths)})
        if self._due("agents", o.agents_s):
            with self._timed("agents"):
                self._push_agents()
        if (a.cfg.cycle.map_rate_hz == 0 and self._due("rebuild", o.rebuild_s)
                and any(sid in g.graph for sid in g.submaps)):
            a.global_map()  # the agent's own cached rebuild; calls map_rebuilt when it renders
        if (self._due("status", o.status_period_s)
                and (self._status_task is None or self._status_task.done())):
            self._status_task = asyncio.create_task(self._ask_status())

    def _push_agents(self) -> None:
        """Every agent's figures, and the fault rules when one switched on or off (or 5 s
        passed)."""
        a = self.agent
        self.hub.publish("agents", self._agents())
        rules = fault_view(getattr(a.transport, "faults", None), a.id, a.clock.now())
        text = json.dumps(rules)
        if text != self._faults_text or self._due("faults", 5.0):
            self._faults_text = text
            self.hub.publish("faults", {"type": "faults", "clock": a.clock.now(),
                                        "rules": rules})

    async def _ask_status(self) -> None:
        """Each other agent's figures, asked of it over Zenoh (while a page is open)."""
        from protocol import keys

        a = self.agent
        if a.transport is None:
            return
        peers = sorted(a.transport.members())

        async def one(peer: str) -> None:
            try:
                replies = await a.transport.get(keys.agent_status(a.fleet, peer), timeout_s=2.0)
            except Exception:  # noqa: BLE001 - a peer that cannot answer now is just stale
                return
            for _key, payload in replies[:1]:
                try:
                    st = json.loads(payload[:65536])
                except ValueError:
                    continue
                if isinstance(st, dict) and st.get("agent") == peer:
                    self.remote[peer] = {**st, "asked_wall": time.time()}

        await asyncio.gather(*(one(p) for p in peers))

    def _agents(self) -> dict[str, Any]:
        a = self.agent
        now = a.clock.now()
        t = a.transport
        heard = t.last_heard() if t is not None and hasattr(t, "last_heard") else {}
        rows = {a.id: {**self.probe.status(), "link": "self", "last_heard_s": 0.0}}
        faults = getattr(t, "faults", None)
        self._seen |= set(self.remote) | set(heard) | (t.members() if t is not None else set())
        self._seen |= faults.agents() if faults is not None else set()  # even if never heard
        for p in sorted(self._seen - {a.id}):
            st = dict(self.remote.get(p, {"agent": p}))
            st["link"] = link_state(t, a.id, p, now)
            st["last_heard_s"] = (round(now - heard[p], 2) if p in heard else None)
            rows[p] = st
        return {"type": "agents", "clock": now, "agents": rows,
                "console": {"cpu_s": round(self.cpu_s, 3), "pages": len(self.hub.clients),
                            "cpu_parts": {k: round(v, 3) for k, v in self.cpu_parts.items()},
                            "send_cpu_s": round(self.hub.cpu_s, 3),
                            "sent_messages": self.hub.sent_messages,
                            "sent_bytes": self.hub.sent_bytes}}

    def _fill(self, box: Outbox) -> None:
        """A new page: everything there is now (and the map rebuilt while nobody watched,
        cut now: its changed tiles follow)."""
        g = self.agent.graph
        self._cut_pending()
        if self.map_info is not None:
            box.put("map", json.dumps({**self.map_info, "replay": True}))
        for (x, y), msg in self.tiles.items():  # marked: not news, no latency to measure
            box.put(f"tile:{x}:{y}", json.dumps({**msg, "replay": True}))
        box.put("graph", json.dumps({"type": "graph", **graph_view(g)}))
        box.put("robots", json.dumps({"type": "robots", "robots": self.robots.view(g)}))
        box.put("agents", json.dumps(self._agents()))
        a = self.agent
        box.put("faults", json.dumps({"type": "faults", "clock": a.clock.now(), "rules":
                                      fault_view(getattr(a.transport, "faults", None), a.id,
                                                 a.clock.now())}))

    # --- HTTP --------------------------------------------------------------------------------

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        """Refuse requests for another host name (DNS rebinding: a page elsewhere that
        resolves its own name to 127.0.0.1) unless ``allow_remote``; time every handler."""
        host = (request.host or "").rsplit(":", 1)[0].lower()
        if not self.allow_remote and host not in LOOPBACK_NAMES | {self.host}:
            raise api.ApiError(403, f"host {host!r} is not this console's")
        # not timed here: time across an await would count whatever else the loop ran
        # meanwhile; the handlers time their own work (``http``), the hub its sends
        resp = await handler(request)
        resp.headers.setdefault("X-Content-Type-Options", "nosniff")
        resp.headers.setdefault("Cache-Control", "no-store")
        resp.headers.setdefault(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data: blob:; connect-src 'self'; "
            "frame-ancestors 'none'")
        return resp

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _state(self, request: web.Request) -> web.Response:
        with self._timed("http"):
            return self._state_response()

    def _state_response(self) -> web.Response:
        g = self.agent.graph
        return web.json_response({
            "agent": self.agent.id, "fleet": self.agent.fleet, "map": self.map_info,
            "graph": graph_view(g), "robots": self.robots.view(g),
            "agents": self._agents()["agents"],
            "faults": fault_view(getattr(self.agent.transport, "faults", None), self.agent.id,
                                 self.agent.clock.now())})

    async def _list_constraints(self, request: web.Request) -> web.Response:
        with self._timed("http"):
            return self._constraints_response()

    def _constraints_response(self) -> web.Response:
        g = self.agent.graph
        ops = [{"id": r.id, "from": f"{r.frm.robot}/{r.frm.seq}", "to": f"{r.to.robot}/{r.to.seq}",
                "enabled": g.enabled(r.id)} for r in g.relatives.values() if r.kind == "operator"]
        ops += [{"id": p.id, "submap": f"{p.node.robot}/{p.node.seq}", "enabled": g.enabled(p.id)}
                for p in g.priors.values() if p.kind == "operator"]
        return web.json_response({"operator": ops, "switches": {
            k: {"enabled": on, "revision": rev} for k, (on, rev) in g.switches.items()}})

    async def _add_constraint(self, request: web.Request) -> web.Response:
        api.check_token(request, self.token)
        data = await api.read_json(request)
        with self._timed("http"):
            req = api.parse_request(data)
            body = api.build_constraint(req, self.agent.graph, self.agent.clock.now())
            key = self._operator_emit(body)
        return web.json_response({"id": body.id, "key": key}, status=201)

    async def _switch(self, request: web.Request) -> web.Response:
        api.check_token(request, self.token)
        action = request.match_info["action"]
        if action not in ("enable", "disable"):
            raise api.ApiError(404, f"no action {action!r}: enable or disable")
        with self._timed("http"):
            body = api.switch_message(self.agent.graph, request.match_info["cid"],
                                      action == "enable")
            key = self._operator_emit(body)
        return web.json_response({"constraint": body.constraint, "enabled": body.enabled,
                                  "revision": body.revision, "key": key})

    def _operator_emit(self, body) -> str:
        from agent.security.runtime import SecurityError

        try:
            return self.agent.operator_emit(body)
        except SecurityError as err:  # no operator identity on this host: nothing was sent
            raise api.ApiError(409, str(err)) from None

    def _gmap(self):
        g = self.agent.graph
        if not any(sid in g.graph for sid in g.submaps):
            raise api.ApiError(404, "no map yet: no submap is placed")
        return self.agent.global_map()

    async def _map_png(self, request: web.Request) -> web.Response:
        from agent.runtime.queries import map_reply

        channel = request.query.get("channel", "rgb")
        if channel not in ("rgb", "r", "g", "b"):
            raise api.ApiError(422, f"channel must be rgb, r, g or b, got {channel[:20]!r}",
                               "channel")
        with self._timed("http"):
            data = map_reply(self._gmap(), {"channel": channel, "format": "png"})
        return web.Response(body=data, content_type="image/png", headers={
            "Content-Disposition": f'attachment; filename="map-{channel}.png"'})

    async def _map_pgm(self, request: web.Request) -> web.Response:
        from agent.mapbuilder.builder.outputs import map_server_bytes

        with self._timed("http"):
            pgm, _ = map_server_bytes(self._gmap())
        return web.Response(body=pgm, content_type="image/x-portable-graymap", headers={
            "Content-Disposition": 'attachment; filename="map.pgm"'})

    async def _map_yaml(self, request: web.Request) -> web.Response:
        from agent.mapbuilder.builder.outputs import map_server_bytes

        with self._timed("http"):
            _, yaml = map_server_bytes(self._gmap())
        return web.Response(text=yaml, content_type="application/x-yaml", headers={
            "Content-Disposition": 'attachment; filename="map.yaml"'})
