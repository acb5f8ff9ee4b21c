"""The agent process every robot and the GCS run: sensors, front-end, store, transport, fleet
graph and mapbuilder cycle wired on one asyncio loop (docs/agent.md).

- produce (robots): reading -> front-end events -> messages -> **store** -> publish (under the
  publish policy, ``publish.py``) -> fleet graph. Persisting first means a crash (even SIGKILL)
  loses nothing the fleet may have seen, and a restart resumes its sequence numbers.
- receive: Zenoh sample or resync reply -> decode, verify the sender's signature against the
  roster, authorise (``agent.security``), replay window for live samples (rejects counted,
  logged once per interval, never stored or applied) -> **store** (highest revision wins) ->
  fleet graph. A delta grid is first rebuilt into the full envelope its sender stored, so
  every store holds full grids.
- cycle (1 Hz of clock time): optimise, (master) lockdowns, match in the time left, map.
- queryables: ``agents/<id>/map``, ``.../graph``, ``.../digest``.

Slow work never runs on Zenoh's threads: the transport hands samples to this loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.clock import Clock, make_clock
from agent.config import AgentConfig
from agent.runtime.codec import (
    GRID_ZSTD_LEVEL,
    Outgoing,
    apply,
    event_messages,
    robot_pose_message,
)
from agent.runtime.cycle import CycleOptions, MapbuilderCycle
from agent.runtime.cycle_loop import CycleLoop
from agent.runtime.fleet_graph import FleetGraph
from agent.runtime.publish import PublishPolicy
from agent.runtime.queries import Answers, graph_snapshot, jsonable, render_map
from agent.runtime.sensing import SensorLoop, make_front_end
from agent.runtime.sources import open_source
from agent.runtime.wiring import make_resync, make_transport
from agent.slam.events import SubmapClosed, SubmapUpdated
from agent.store import Store
from agent.transport import MessageClass
from gcs_master.lockdown import LockdownOptions, LockdownPolicy
from protocol import envelope, grid_delta, keys, registry
from protocol.errors import DecodeError
from protocol.messages import Lockdown, RobotPose, SubmapGrid
from protocol.submap import SubmapId

log = logging.getLogger(__name__)


class Agent:
    """One fleet member. ``run()`` until ``stop()`` (or SIGTERM/SIGINT via :func:`run_agent`)."""

    def __init__(self, cfg: AgentConfig, clock: Clock | None = None) -> None:
        self.cfg = cfg
        self.id = cfg.agent.id
        self.fleet = cfg.fleet.name
        self.clock = clock or make_clock(cfg.clock.kind, cfg.clock.start_wall, cfg.clock.scale)
        self.is_master = cfg.agent.master
        self.graph = FleetGraph(honour_lockdowns=not self.is_master,
                                own_robot=self.id if cfg.agent.role == "robot" else None)
        self.policy = (LockdownPolicy(LockdownOptions(
            translation_m=cfg.master.lockdown_translation_m,
            rotation_rad=float(np.deg2rad(cfg.master.lockdown_rotation_deg))))
            if self.is_master else None)
        self.cycle = MapbuilderCycle(
            self.graph, self.id,
            CycleOptions(match_budget_s=0.5 * self.clock.to_wall(1.0 / cfg.cycle.rate_hz),
                         matcher=cfg.cycle.matcher, matcher_duty=cfg.cycle.matcher_duty,
                         robot_policy=cfg.agent.role == "robot"),
            lockdown_policy=self.policy)
        self.store = None
        self.transport = None
        self.resync = None
        self.slam = None
        self._stop = asyncio.Event()
        self._opened: dict[SubmapId, float] = {}
        from agent.rejects import RejectLog
        from agent.security.runtime import AgentSecurity

        # signing key, roster gate, Zenoh mTLS + ACL; raises SecurityError without material
        # unless security.insecure
        self.security = AgentSecurity(cfg.security, self.id, self.fleet, cfg.agent.role,
                                      cfg.agent.master)
        self.reject_log = RejectLog(self.id)  # one log line per interval, not per payload
        self.cycle_loop = CycleLoop(self)
        self.cycle_log = self.cycle_loop.log  # each cycle's figures (summary, console)
        self.trajectory: list[tuple[float, str, int, float, float, float]] = []
        self.sensors_done = cfg.agent.role != "robot"
        self.sensors_done_at: float | None = None
        self.started_wall = time.time()
        self._map_cache: tuple[Any, Any] | None = None
        self._operator_seq = 0
        self.robot_poses: dict[str, RobotPose] = {}  # the newest of each robot
        self.ros2_output = None
        self.ros2_source = None
        self._builder = None
        self.applied = 0
        self.publishing = PublishPolicy(self.id, delta_grids=cfg.budget.delta_grids,
                                        grid_level=GRID_ZSTD_LEVEL)
        self.web = None  # the operator's console (agent/web/), when [web] listen is set

    @property
    def rejects(self) -> dict[str, int]:
        """Rejected payloads by reason (the reject log's totals)."""
        return self.reject_log.totals

    @property
    def emitted(self) -> dict[str, list[int]]:
        """What this agent produced, by cause: ``[messages, bytes]`` (the publish policy's)."""
        return self.publishing.emitted

    @property
    def deltas(self) -> dict[str, Any]:
        """Delta grids sent, resolved and refused (the publish policy's counts)."""
        return self.publishing.deltas

    # --- lifecycle --------------------------------------------------------------------------

    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        Path(self.cfg.store.path).parent.mkdir(parents=True, exist_ok=True)
        self.store = Store(self.cfg.store.path)
        self._replay_store()
        self.transport = self._make_transport()
        await self.transport.start(loop)
        self.transport.subscribe(keys.fleet_all(self.fleet), self._on_sample)
        # digests are mostly resync's traffic, so they are charged to the budget, as CONTROL:
        # small, and a digest stuck behind a grid backlog would stall every catch-up; map and
        # graph answers go at once (a person or a test is waiting), counted but not charged
        answers = Answers(self)
        self.transport.queryable(keys.agent_digest(self.fleet, self.id), answers.digest,
                                 cls=MessageClass.CONTROL, budgeted=True)
        self.transport.queryable(keys.agent_graph(self.fleet, self.id), answers.graph)
        self.transport.queryable(keys.agent_map(self.fleet, self.id), answers.map)
        from agent.web import start_console, status_handler

        self.transport.queryable(keys.agent_status(self.fleet, self.id), status_handler(self))
        self.resync = self._make_resync()
        if self.resync is not None:
            await self.resync.start()
        self.web = await start_console(self)
        tasks = [asyncio.create_task(self.cycle_loop.run(), name="cycle")]
        if self.cfg.agent.role == "robot":
            tasks.append(asyncio.create_task(self._sensor_loop(), name="sensors"))
        if self.cfg.ros2_publishes():
            from agent.ros2.bridge import RosOutputLoop

            self.ros2_output = RosOutputLoop(self)
            tasks.append(asyncio.create_task(self.ros2_output.run(), name="ros2"))
        log.info("agent %s (%s%s) up in fleet %s%s", self.id, self.cfg.agent.role,
                 ", master" if self.is_master else "", self.fleet,
                 "" if self.security.roster is None else
                 f", roster version {self.security.roster.version}")
        self.security.warn_insecure()
        try:
            stop_wait = asyncio.create_task(self._stop.wait())
            pending = {stop_wait, *tasks}
            while not self._stop.is_set():
                # a task that ends normally (the sensors, at the end of their log) is fine; one
                # that fails takes the agent down with its traceback rather than limping on
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    if t is not stop_wait and t.exception() is not None:
                        raise t.exception()  # type: ignore[misc]
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            if self.ros2_source is not None:
                with contextlib.suppress(Exception):
                    self.ros2_source.close()
            self.reject_log.flush()
            if self.web is not None:
                with contextlib.suppress(Exception):
                    await self.web.close()
            self.write_summary()
            if self.resync is not None:
                with contextlib.suppress(Exception):
                    await self.resync.close()
            with contextlib.suppress(Exception):
                await self.transport.close()
            self.store.close()

    def _make_transport(self):
        return make_transport(self.cfg, self.security, self.clock)

    def _make_resync(self):
        return make_resync(self.cfg, self.transport, self.store, self.clock, self._on_resynced,
                           self.security)

    # --- persistence ------------------------------------------------------------------------

    def _replay_store(self) -> None:
        """Rebuild the fleet graph from the store (a restart resumes where it stopped)."""
        n = 0
        for item in self.store.items(keys.fleet_prefix(self.fleet)):
            key, data = item.key, item.payload
            try:
                env = self.security.decode_stored(data, key)
            except DecodeError as err:  # a store written by an older build, say
                self._reject(key, err)
                continue
            self.security.remember(env)  # a live replay of it is then refused
            self._apply(env.body)
            if isinstance(env.body, Lockdown) and self.policy is not None:
                self.policy.restore(env.body.id, np.asarray(env.body.pose), env.body.epoch)
            n += 1
        self._own_seq_floor = self._max_own_submap_seq()
        if n:
            log.info("%s: resumed %d items from %s", self.id, n, self.cfg.store.path)

    def _max_own_submap_seq(self) -> int:
        own = [sid.seq for sid in self.graph.submaps if sid.robot == self.id]
        own += [sid.seq for sid in self.graph.nodes() if sid.robot == self.id]
        return max(own, default=-1)

    def _produce(self, event: object) -> None:
        """A front-end event to the fleet: persisted and applied at once, published at once or,
        for a revision of a still-open submap, when the publish policy's hold ends
        (``agent/runtime/publish.py``)."""
        if isinstance(event, SubmapUpdated) and event.submap.closed:
            return  # the front-end pairs the final revision with SubmapClosed: publish it once
        if (isinstance(event, SubmapUpdated) and not event.submap.closed
                and not self.publishing.worth_sending(event.submap)):
            return
        outs = event_messages(self.fleet, self.id, event, self.clock.now(), self._opened)
        if isinstance(event, SubmapUpdated | SubmapClosed):
            self.publishing.produced(event.submap)
            if self.publishing.should_hold(event.submap):
                pending = []
                for out in outs:  # stored and applied now (resync serves it), published later
                    pending.append((out, self._persist(out)))
                    self._apply(out.body)
                self.publishing.hold(event.submap.id, self.clock.now(), pending)
                return
        for out in outs:
            self._emit(out)

    def _release_held(self, force: bool = False) -> None:
        """Publish the held open-submap revisions whose hold is over (all with ``force``)."""
        for pending in self.publishing.release(self.clock.now(), force):
            for out, data in pending:
                self._publish(out, data)

    def _persist(self, out: Outgoing, stamp: float | None = None) -> bytes:
        """Encode and store ``out`` (``stamp``: the envelope's, default now; a body stamp equal
        to it is not sent twice); returns the stored envelope, the bytes to publish."""
        seq = int(self.store.next_seq(self.id))
        data = envelope.encode(out.body, sender=self.id, seq=seq,
                               stamp=self.clock.now() if stamp is None else stamp,
                               signer=self.security.signer)
        self.store.put(out.key, self._revision(out.body, seq), data)
        return data

    def _publish(self, out: Outgoing, data: bytes) -> None:
        if isinstance(out.body, SubmapGrid):
            data = self.publishing.live_grid(out.body, data, frozenset(self.transport.members()),
                                             self.transport.holding, self._grids_queued,
                                             self.security.signer)
        self.transport.publish(out.key, data, out.cls, replace=True)
        self.publishing.count_sent(out.body, len(data))

    def _grids_queued(self) -> bool:
        classes = self.transport.stats().get("classes", {})
        return bool(classes.get("GRID", {}).get("queued", 0))

    def _emit(self, out: Outgoing, stamp: float | None = None) -> None:
        """Persist, then publish, then apply: the order that makes a crash lose nothing."""
        self._publish(out, self._persist(out, stamp))
        self._apply(out.body)

    @staticmethod
    def _revision(body, seq: int) -> int:
        hint = body.revision_hint
        return seq if hint is None else hint

    def _apply(self, body) -> None:
        if isinstance(body, RobotPose):  # not part of the graph; the ROS output shows them
            held = self.robot_poses.get(body.robot)
            if held is None or body.stamp >= held.stamp:
                self.robot_poses[body.robot] = body
        try:
            if apply(self.graph, body):
                self.applied += 1
        except ValueError as err:  # GraphError: a constraint the optimiser cannot take
            log.warning("%s: not applied (%s): %s", self.id, type(body).__name__, err)
        if self.web is not None:
            self.web.applied(body)

    def operator_emit(self, body) -> str:
        """Store, publish (CONTROL) and apply an operator message made by the console
        (a ``Constraint`` of kind operator, a ``ConstraintSwitch``); returns its key. In a
        secured fleet it is signed as the operator identity (``web.operator``, default the
        roster's one operator): raises ``SecurityError`` when this agent's material has none."""
        out = Outgoing(registry.key_for(self.fleet, body), body, MessageClass.CONTROL)
        if self.security.insecure:
            self._emit(out)
            return out.key
        ident = self.security.operator_identity(self.cfg.web.operator)
        # the operator's own sequence, on the clock like `magicmap operator`'s: never reused
        self._operator_seq = seq = max(time.time_ns() // 1000, self._operator_seq + 1)
        data = envelope.encode(body, sender=ident.agent_id, seq=seq, stamp=self.clock.now(),
                               signer=ident.signer)
        self.store.put(out.key, self._revision(body, seq), data)
        self._publish(out, data)
        self._apply(body)
        return out.key

    # --- receive path -----------------------------------------------------------------------

    def _reject(self, key: str, err: Exception) -> None:
        self.reject_log.record_error(key, err)  # a summary line per interval, not per payload

    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            parsed = keys.parse(key)
        except keys.InvalidKey as err:
            self._reject(key, err)
            return
        if parsed.kind not in registry.LIVE_KINDS:
            return  # liveliness and queryable keys: not items of the subscription
        try:
            env = self.security.decode_live(payload, key)  # roster, policy, replay window
        except DecodeError as err:
            self._reject(key, err)
            return
        if env.sender == self.id:
            return  # our own publication, already stored and applied
        self._receive(key, payload, env)

    def _on_resynced(self, key: str, payload: bytes) -> None:
        """An item fetched by resync (already decoded and stored by it, or not: be idempotent)."""
        try:
            env = self.security.decode_resync(payload, key)  # no replay check: re-delivered
        except DecodeError as err:
            self._reject(key, err)
            return
        self._receive(key, payload, env)

    def _receive(self, key: str, payload: bytes, env) -> None:
        if isinstance(env.body, SubmapGrid) and env.body.is_delta:
            full = self._resolve_delta(key, env)
            if full is None:
                return
            payload, env = full
        if self.store.put(key, env.revision, payload):
            self._apply(env.body)

    def _resolve_delta(self, key: str, env) -> tuple[bytes, Any] | None:
        """A delta grid to the full envelope its sender stored (what this agent stores), or
        None: without its base (``deltas["no_base"]``, not a reject) or corrupt (a reject),
        it is dropped and a resync round with the sender brings the full grid
        (docs/protocol.md, "Delta grids")."""
        body = env.body
        held = self.graph.submaps.get(body.id)
        if held is not None and (held.revision, held.closed) >= (body.revision, body.closed):
            return None  # already hold this revision or a newer one: a late duplicate
        try:
            full = grid_delta.resolve(body, held)
            data = envelope.rebuild_full(env, full)
            full_env = self.security.decode_resync(data, key)  # current key, no replay check
        except grid_delta.DeltaError as err:
            if err.reason == "delta-base":
                self.publishing.deltas["no_base"] += 1
                log.info("%s: %s; resync brings the full grid", self.id, err)
            else:
                self._reject(key, DecodeError(err.reason, str(err), key))
            self._ask_resync(env.sender)
            return None
        except ValueError as err:  # DecodeError of the rebuilt envelope, or a bug
            self._reject(key, DecodeError("delta-rebuild", str(err), key))
            self._ask_resync(env.sender)
            return None
        self.publishing.deltas["resolved"] += 1
        return data, full_env

    def _ask_resync(self, peer: str) -> None:
        if self.resync is not None and peer in self.transport.members():
            self.resync.request(peer, full=True)

    # --- sensors ----------------------------------------------------------------------------

    async def _sensor_loop(self) -> None:
        if self.cfg.sensors.source == "ros2":  # live topics: an async source
            from agent.ros2.source import RosSensorSource

            # before scans flow, not in the first matching pass (docs/ros2.md, "Robot side")
            await asyncio.to_thread(self.cycle.open_matcher_gpu)
            source = self.ros2_source = RosSensorSource(
                self.cfg.ros2, idle_end_s=self.cfg.ros2.end_after_idle_s)
            await asyncio.to_thread(source.start, asyncio.get_running_loop())
        else:
            source = open_source(self.cfg.sensors)
        if source is None:
            self.sensors_done = True
            return
        self.slam, restamper = make_front_end(self.cfg, self._own_seq_floor + 1)
        rate = self.cfg.cycle.pose_rate_hz
        sim_paced = self.cfg.clock.kind == "sim" and self.cfg.sensors.source == "sim"
        loop = SensorLoop(self.slam, self.clock, sim_paced=sim_paced,
                          pose_period=1.0 / rate if rate > 0 else np.inf,
                          produce=self._produce, after_reading=self._release_held,
                          publish_pose=self._publish_pose, stopped=self._stop.is_set,
                          trajectory=self.trajectory, restamper=restamper)
        finished = await loop.run(source)
        if self.ros2_source is not None:
            self.ros2_source.close()
        if not finished:
            return
        for event in self.slam.finish():  # close the last submap: no more scans will come
            self._produce(event)
        self._release_held(force=True)
        self.sensors_done = True
        self.sensors_done_at = self.clock.now()
        log.info("%s: sensor source finished at t=%.1f", self.id, self.sensors_done_at)

    def _publish_pose(self, sid: SubmapId, local: np.ndarray) -> None:
        """Send where the robot is, when the publish policy says it is due (moved, or the
        heartbeat). No global pose: no receiver reads it (each agent composes its own estimate
        of the submap's pose with ``pose``)."""
        now = self.clock.now()
        if not self.publishing.pose_due(sid, local, now):
            return
        # the envelope's stamp is the pose's: the body then carries neither it nor the robot
        self._emit(robot_pose_message(self.fleet, self.id, sid, local, now), stamp=now)

    # --- queries ----------------------------------------------------------------------------

    def global_map(self):
        """The fused global map at the current poses (cached until the graph changes)."""
        version = (self.graph.version, len(self.graph.submaps),
                   sum(sm.revision for sm in self.graph.submaps.values()))
        if self._map_cache is None or self._map_cache[0] != version:
            if self._builder is None:
                from agent.mapbuilder.builder import BuilderOptions, MapBuilder

                self._builder = MapBuilder(BuilderOptions(), datum=tuple(self.cfg.fleet.datum))
            # dropped first: the builder redraws its frame in place when no one holds it
            self._map_cache = None
            self._map_cache = (version, render_map(self.graph, self._builder))
            if self.web is not None:
                self.web.map_rebuilt(self._map_cache[1])
        return self._map_cache[1]

    # --- reporting --------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        ts = self.transport.stats() if self.transport is not None else {}
        return {"transport": jsonable(ts), "rejects": dict(self.rejects),
                "security": self.security.stats(),
                "applied": self.applied, "clock": self.clock.now(),
                **self.publishing.stats(),
                "ros2_input": (self.ros2_source.stats.as_dict()
                               if self.ros2_source is not None else None),
                "wall_s": time.time() - self.started_wall}

    def summary(self) -> dict[str, Any]:
        return {
            "agent": self.id, "role": self.cfg.agent.role, "master": self.is_master,
            "fleet": self.fleet, "clock_end": self.clock.now(), "pid": os.getpid(),
            "cpu_s": time.process_time(),
            "web_cpu_s": self.web.cpu_s if self.web is not None else None,
            "web_cpu_parts": ({**self.web.cpu_parts, "send": self.web.hub.cpu_s}
                              if self.web is not None else None),
            "sensors_done_at": self.sensors_done_at,
            "stats": self.stats(), "cycles": self.cycle_log, "trajectory": self.trajectory,
            "graph": graph_snapshot(self.graph, self.id, self.clock.now(), self.is_master),
        }

    def write_summary(self) -> Path:
        """``<store>.summary.json`` beside the store: what the demo report reads at the end."""
        path = Path(self.cfg.store.path).with_suffix(".summary.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.summary()))
        tmp.replace(path)
        return path


def run_agent(cfg: AgentConfig, agent_class: type[Agent] = Agent) -> int:
    """Run one agent until SIGTERM or SIGINT (or its launcher's death, ``agent.lifeline``);
    returns the process exit code.

    ``agent_class`` lets a test harness run a subclass (the load fleet's synthetic robots)
    through the same start-up and signal handling."""

    if cfg.clock.kind == "sim" and cfg.clock.start_wall is None:
        log.warning("%s: simulated clock without clock.start_wall: its time starts now and is "
                    "not shared with other agents (launch with --clock-start, or use "
                    "deploy/launch.py --sim-start-delay)", cfg.agent.id)

    async def main() -> None:
        from agent import lifeline

        agent = agent_class(cfg)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, agent.stop)
        lifeline.watch(loop, agent.stop)  # started by a launcher: stop when it dies
        await agent.run()

    asyncio.run(main())
    return 0

