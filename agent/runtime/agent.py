"""The agent process: every robot and the GCS run this, wiring sensors, front-end, store,
transport, fleet graph and mapbuilder cycle together on one asyncio loop.

Paths through it:

- produce (robots): sensor reading -> front-end events -> protocol messages -> **store** ->
  transport publish -> fleet graph. Persisting first means a message the fleet may have seen is
  never lost by a crash, and a restarted agent (even after SIGKILL) resumes from its store with
  its envelope and submap sequence numbers continuing.
- receive: Zenoh sample -> decode and validate (bad payloads counted and logged once per key and
  reason, never applied) -> **store** (keeps the highest revision; duplicates are no-ops) ->
  fleet graph. A delta grid (a revision sent against the one before, ``protocol.grid_delta``)
  is first rebuilt into the full envelope its sender stored, so every store holds full grids.
- cycle (1 Hz of clock time by default): optimise, (master) broadcast lockdowns for submaps that
  moved, match in the time left, rebuild the map at a set rate or when queried.
- queryables: ``agents/<id>/map`` (PNG or raw tiles), ``.../graph`` (JSON), ``.../digest``.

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
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from agent.clock import Clock, make_clock
from agent.config import AgentConfig
from agent.geometry import wrap_angle
from agent.runtime import storage
from agent.runtime.codec import (
    GRID_ZSTD_LEVEL,
    Outgoing,
    apply,
    event_messages,
    lockdown_message,
    match_message,
    robot_pose_message,
)
from agent.runtime.cycle import CycleOptions, MapbuilderCycle
from agent.runtime.fleet_graph import FleetGraph
from agent.runtime.queries import graph_snapshot, render_map
from agent.runtime.sources import open_source
from agent.slam.events import SubmapClosed, SubmapUpdated
from agent.submap import SubmapId
from agent.transport import MessageClass
from gcs_master.lockdown import LockdownOptions, LockdownPolicy
from protocol import envelope, grid_delta, keys
from protocol.errors import DecodeError
from protocol.messages import Constraint, Lockdown, RobotPose, SubmapGrid

log = logging.getLogger(__name__)

#: wall seconds of sensor processing between yields to the event loop when running behind the
#: clock, so sending and receiving never starve
SLICE_S = 0.02
TRAJECTORY_PERIOD_S = 1.0
#: clock seconds an open submap's revision waits before it is published (see Agent._produce);
#: 0 publishes at once
OPEN_REVISION_HOLD_S = 2.0
#: an open submap's revision changing fewer cells (occupancy or vertical) than this since the
#: last one produced is skipped (see Agent._worth_sending): 100 cells = 1 m^2 at 10 cm
MIN_CHANGED_CELLS = 100
#: a robot pose that moved less than this (metres) and turned less than POSE_MIN_TURN_RAD in
#: the same submap since the last one sent is skipped, unless POSE_HEARTBEAT_S clock seconds
#: passed since then: a parked robot sends its pose every 5 s, not at the pose rate
POSE_MIN_MOVE_M = 0.05
POSE_MIN_TURN_RAD = float(np.deg2rad(1.0))
POSE_HEARTBEAT_S = 5.0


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
        self.rejects: Counter[str] = Counter()
        self._logged_rejects: set[tuple[str, str]] = set()
        from agent.rejects import RejectLog
        from agent.security.runtime import AgentSecurity

        self.security = AgentSecurity(cfg.security, self.id)  # fleet key, Zenoh auth
        self.reject_log = RejectLog(self.id)  # one log line per interval, not per payload
        self.cycle_log: list[dict[str, float]] = []
        self.trajectory: list[tuple[float, str, int, float, float, float]] = []
        self.sensors_done = cfg.agent.role != "robot"
        self.sensors_done_at: float | None = None
        self.started_wall = time.time()
        self._map_cache: tuple[Any, Any] | None = None
        self._builder = None
        self._last_map_build = -1e18
        self.applied = 0
        self._matcher_free_at = 0.0
        self.emitted: dict[str, list[int]] = {}
        self._held: dict[SubmapId, tuple[float, list[tuple[Outgoing, bytes]]]] = {}
        self.open_revisions_superseded = 0
        self.open_revisions_published = 0
        self.open_revisions_unchanged = 0
        self.revision_changes: list[int] = []  # cells each later open revision changed
        self._last_cells: dict[SubmapId, Any] = {}  # the last revision produced, per open submap
        self._last_pose: tuple[float, SubmapId, np.ndarray] | None = None  # last one sent
        self.poses_skipped = 0
        #: per open submap, the last revision published and who was reachable then
        self._live_grids: dict[SubmapId, tuple[Any, frozenset[str]]] = {}
        #: delta grids: sent (count, bytes, what the full grids would have cost), why a revision
        #: with a published base still went full, deltas received and resolved, and deltas
        #: received without their base (left to resync, which brings the full grid)
        self.deltas: dict[str, Any] = {"sent": 0, "bytes": 0, "full_bytes": 0,
                                       "full": Counter(), "resolved": 0, "no_base": 0}
        self.web = None  # the operator's console (agent/web/), when [web] listen is set
        self.robot_poses: dict[str, RobotPose] = {}  # each robot's latest pose message

    # --- lifecycle --------------------------------------------------------------------------

    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self.store = storage.open_store(self.cfg.store.path)
        self._replay_store()
        self.transport = self._make_transport()
        await self.transport.start(loop)
        self.transport.subscribe(keys.fleet_all(self.fleet), self._on_sample)
        # digests are mostly resync's traffic, so they are charged to the budget, as CONTROL:
        # small, and a digest stuck behind a grid backlog would stall every catch-up; map and
        # graph answers go at once (a person or a test is waiting), counted but not charged
        self.transport.queryable(keys.agent_digest(self.fleet, self.id), self._q_digest,
                                 cls=MessageClass.CONTROL, budgeted=True)
        self.transport.queryable(keys.agent_graph(self.fleet, self.id), self._q_graph)
        self.transport.queryable(keys.agent_map(self.fleet, self.id), self._q_map)
        from agent.web import start_console, status_handler

        self.transport.queryable(keys.agent_status(self.fleet, self.id), status_handler(self))
        self.resync = self._make_resync()
        if self.resync is not None:
            await self.resync.start()
        self.web = await start_console(self)
        tasks = [asyncio.create_task(self._cycle_loop(), name="cycle")]
        if self.cfg.agent.role == "robot":
            tasks.append(asyncio.create_task(self._sensor_loop(), name="sensors"))
        log.info("agent %s (%s%s) up in fleet %s", self.id, self.cfg.agent.role,
                 ", master" if self.is_master else "", self.fleet)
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
            storage.close(self.store)

    def _make_transport(self):
        from agent.transport import Transport, TransportOptions

        faults = None
        if self.cfg.faults.file is not None:
            from agent.faults import load_fault_plan

            faults = load_fault_plan(self.cfg.faults.file)
        z = self.cfg.zenoh
        opts = TransportOptions(mode=z.mode, listen=list(z.listen), connect=list(z.connect),
                                multicast_scouting=z.multicast_scouting,
                                lease_s=z.lease_s, rejoin_gap_s=z.rejoin_gap_s,
                                budget_bps=self.cfg.budget.bps,
                                burst_bits=self.cfg.budget.burst_bits)
        opts = self.security.transport_options(opts)  # Zenoh mTLS/usrpwd/ACL when configured
        return Transport(opts, fleet=self.fleet, agent_id=self.id, clock=self.clock,
                         faults=faults)

    def _make_resync(self):
        from agent.resync import Resync, ResyncOptions

        opts = ResyncOptions(period_s=self.cfg.resync.period_s,
                             timeout_s=self.cfg.resync.timeout_s,
                             fetch_retries=self.cfg.resync.fetch_retries)
        return Resync(transport=self.transport, store=self.store, fleet=self.fleet,
                      agent_id=self.id, clock=self.clock, on_item=self._on_resynced,
                      options=opts)

    # --- persistence ------------------------------------------------------------------------

    def _replay_store(self) -> None:
        """Rebuild the fleet graph from the store (a restart resumes where it stopped)."""
        n = 0
        for key, data in storage.items(self.store, keys.fleet_prefix(self.fleet)):
            try:
                env = self.security.decode_stored(data, key)
            except DecodeError as err:  # a store written by an older build, say
                self._reject(key, err)
                continue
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
        for a revision of a still-open submap, after :data:`OPEN_REVISION_HOLD_S`.

        Why the hold: the front-end renders an open submap every 5 s (the paper's update
        period) and most submaps close a second or two later (in the small demo 28 of the 36
        that lived past 5 s closed within 2 s), so the open revision is mostly superseded by
        the closed one before anyone could use it - about a third of a robot's grid bytes. A
        held revision is in the store (resync serves it) and goes out if the submap is still
        open when the hold ends; the close (or a newer revision) replaces it.
        """
        if isinstance(event, SubmapUpdated) and event.submap.closed:
            return  # the front-end pairs the final revision with SubmapClosed: publish it once
        if (isinstance(event, SubmapUpdated) and not event.submap.closed
                and not self._worth_sending(event.submap)):
            self.open_revisions_unchanged += 1
            return
        outs = event_messages(self.fleet, self.id, event, self.clock.now(), self._opened)
        if isinstance(event, SubmapUpdated | SubmapClosed):
            sid = event.submap.id
            self._last_cells[sid] = event.submap
            if event.submap.closed:
                self._last_cells.pop(sid, None)
            held = self._held.pop(sid, None)
            if held is not None:
                self.open_revisions_superseded += 1
            if not event.submap.closed and OPEN_REVISION_HOLD_S > 0:
                pending = []
                for out in outs:  # stored and applied now (resync serves it), published later
                    pending.append((out, self._persist(out)))
                    self._apply(out.body)
                self._held[sid] = (self.clock.now() + OPEN_REVISION_HOLD_S, pending)
                return
        for out in outs:
            self._emit(out)

    def _worth_sending(self, submap) -> bool:
        """Does this open revision change enough cells since the last one produced?

        A robot standing still renders the same cells every 5 s (one small-demo submap lived
        53 s and was rendered 11 times); a revision that changes fewer than
        :data:`MIN_CHANGED_CELLS` cells is not produced at all - not stored, not sent - since
        the next revision or the close carries everything anyway."""
        last = self._last_cells.get(submap.id)
        if last is None or last.occupancy.shape != submap.occupancy.shape:
            return True
        changed = int(np.count_nonzero(last.occupancy != submap.occupancy)
                      + np.count_nonzero(last.vertical != submap.vertical))
        self.revision_changes.append(changed)
        return changed >= MIN_CHANGED_CELLS

    def _release_held(self, force: bool = False) -> None:
        """Publish the held open-submap revisions whose hold is over (all with ``force``)."""
        if not self._held:
            return
        now = self.clock.now()
        for sid in [s for s, (due, _) in self._held.items() if force or due <= now]:
            _, pending = self._held.pop(sid)
            for out, data in pending:
                self._publish(out, data)
            self.open_revisions_published += 1

    def _persist(self, out: Outgoing, stamp: float | None = None) -> bytes:
        """Encode and store ``out`` (``stamp``: the envelope's, default now; a body stamp equal
        to it is not sent twice); returns the stored envelope, the bytes to publish."""
        seq = storage.next_seq(self.store, self.id)
        data = envelope.encode(out.body, sender=self.id, seq=seq,
                               stamp=self.clock.now() if stamp is None else stamp,
                               key=self.security.key)
        storage.put(self.store, out.key, data, self._revision(out.body, seq))
        return data

    def _publish(self, out: Outgoing, data: bytes) -> None:
        if isinstance(out.body, SubmapGrid):
            data = self._live_grid_payload(out.body, data)
        self.transport.publish(out.key, data, out.cls, replace=True)
        self._count_emitted(out, len(data))

    def _live_grid_payload(self, grid: SubmapGrid, full_data: bytes) -> bytes:
        """What goes on the wire for this grid revision: ``full_data`` (the stored envelope),
        or a delta against the revision of the same submap published before it.

        Why: an open submap is re-sent every few seconds and once more when it closes, each
        revision mostly the cells of the one before; the delta sends about what changed
        (``protocol.grid_delta``). The store keeps the full grid, so resync serves only full
        grids, and a receiver that missed the base refuses the delta and gets the full grid
        from resync. So a delta is sent only when the base has surely left this agent and
        every peer reachable now was reachable then: the transport is not holding (peers are
        reachable), no grid is waiting in its queue (a base still queued would be replaced by
        its own delta and never arrive), and no member (re)joined since the base went out (a
        robot back from a dropout missed it)."""
        sid = grid.id
        members = frozenset(self.transport.members())
        published = self._live_grids.pop(sid, None)
        if not grid.closed:  # a closed revision is the last: nothing will be a delta of it
            self._live_grids[sid] = (grid.to_submap(), members)
        if published is None or not self.cfg.budget.delta_grids:
            return full_data
        base, members_then = published
        why = None
        if self.transport.holding:
            why = "holding"
        elif self._grids_queued():
            why = "queued"
        elif not members <= members_then:
            why = "joined"
        try:
            delta = None if why else grid_delta.make_delta(grid, base, GRID_ZSTD_LEVEL)
            data = b"" if delta is None else envelope.encode_delta(full_data, delta,
                                                                   key=self.security.key)
        except Exception as err:  # noqa: BLE001 - a delta is an optimisation: never fatal
            log.warning("%s: delta of grid %s failed, sent in full: %r", self.id, sid, err)
            delta, why = None, "error"
        if delta is None:
            self.deltas["full"][why or "geometry"] += 1
            return full_data
        if len(data) >= len(full_data):
            self.deltas["full"]["larger"] += 1
            return full_data
        self.deltas["sent"] += 1
        self.deltas["bytes"] += len(data)
        self.deltas["full_bytes"] += len(full_data)
        return data

    def _grids_queued(self) -> bool:
        classes = self.transport.stats().get("classes", {})
        return bool(classes.get("GRID", {}).get("queued", 0))

    def _emit(self, out: Outgoing, stamp: float | None = None) -> None:
        """Persist, then publish, then apply: the order that makes a crash lose nothing."""
        self._publish(out, self._persist(out, stamp))
        self._apply(out.body)

    def _count_emitted(self, out: Outgoing, nbytes: int) -> None:
        """Tally what this agent produced, by cause (``grid_open``/``grid_closed``, ``meta``,
        ``constraint:<kind>``, ``pose``, ``lockdown``): with the transport's per-kind counts of
        what actually went out, the report says where the bytes go and why."""
        body = out.body
        name = type(body).__name__
        if isinstance(body, SubmapGrid):
            name = "grid_closed" if body.closed else "grid_open"
        elif isinstance(body, Constraint):
            name = f"constraint:{body.kind}"
        row = self.emitted.setdefault(name, [0, 0])
        row[0] += 1
        row[1] += nbytes

    @staticmethod
    def _revision(body, seq: int) -> int:
        hint = body.revision_hint
        return seq if hint is None else hint

    def _apply(self, body) -> None:
        try:
            if apply(self.graph, body):
                self.applied += 1
        except ValueError as err:  # GraphError: a constraint the optimiser cannot take
            log.warning("%s: not applied (%s): %s", self.id, type(body).__name__, err)
        if isinstance(body, RobotPose):
            held = self.robot_poses.get(body.robot)
            if held is None or held.stamp <= body.stamp:
                self.robot_poses[body.robot] = body
        if self.web is not None:
            self.web.applied(body)

    def operator_emit(self, body) -> str:
        """Store, publish (CONTROL) and apply an operator message made by the console
        (a ``Constraint`` of kind operator, a ``ConstraintSwitch``); returns its key."""
        out = Outgoing(envelope.key_for(self.fleet, body), body, MessageClass.CONTROL)
        self._emit(out)
        return out.key

    # --- receive path -----------------------------------------------------------------------

    def _reject(self, key: str, err: Exception) -> None:
        reason = getattr(err, "reason", type(err).__name__)
        self.rejects[reason] += 1
        self.reject_log.record_error(key, err)  # a summary line per interval, not per payload

    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            parsed = keys.parse(key)
        except keys.InvalidKey as err:
            self._reject(key, err)
            return
        if parsed.kind in (keys.Kind.AGENT_LIVELINESS, keys.Kind.AGENT_MAP,
                           keys.Kind.AGENT_GRAPH, keys.Kind.AGENT_DIGEST,
                           keys.Kind.AGENT_STATUS):
            return
        try:
            env = self.security.decode_live(payload, key)  # signature + replay when keyed
        except DecodeError as err:
            self._reject(key, err)
            return
        if env.sender == self.id:
            return  # our own publication, already stored and applied
        self._receive(key, payload, env)

    def _on_resynced(self, key: str, payload: bytes) -> None:
        """An item fetched by resync (already decoded and stored by it, or not: be idempotent)."""
        try:
            env = self.security.decode_stored(payload, key)  # resync re-delivers old ones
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
        if storage.put(self.store, key, payload, env.revision):
            self._apply(env.body)

    def _resolve_delta(self, key: str, env) -> tuple[bytes, Any] | None:
        """A delta grid to the full envelope its sender stored (what this agent then stores,
        so its store, like every store, holds full grids), or None.

        The base is the revision the fleet graph holds. Without it (missed live) or with a
        different one, the delta is dropped (counted as ``deltas["no_base"]`` and logged; not
        a reject: nothing is wrong with it) and a resync round with the sender is asked for:
        this agent's digest still lists the older revision (or none), so the round fetches the
        full grid. A corrupt delta (reason ``grid``) or a rebuilt envelope whose signature
        fails (``delta-rebuild``: a receiver whose zstd compresses differently, or a bug) is
        a reject, and resync is asked the same way."""
        body = env.body
        held = self.graph.submaps.get(body.id)
        if held is not None and (held.revision, held.closed) >= (body.revision, body.closed):
            return None  # already hold this revision or a newer one: a late duplicate
        try:
            full = grid_delta.resolve(body, held)
            data = envelope.rebuild_full(env, full)
            full_env = self.security.decode_stored(data, key)
        except grid_delta.DeltaError as err:
            if err.reason == "delta-base":
                self.deltas["no_base"] += 1
                log.info("%s: %s; resync brings the full grid", self.id, err)
            else:
                self._reject(key, DecodeError(err.reason, str(err), key))
            self._ask_resync(env.sender)
            return None
        except ValueError as err:  # DecodeError of the rebuilt envelope, or a bug
            self._reject(key, DecodeError("delta-rebuild", str(err), key))
            self._ask_resync(env.sender)
            return None
        self.deltas["resolved"] += 1
        return data, full_env

    def _ask_resync(self, peer: str) -> None:
        if self.resync is not None and peer in self.transport.members():
            self.resync.request(peer, full=True)

    # --- sensors ----------------------------------------------------------------------------

    def _make_slam(self):
        """The front-end, numbering submaps on from the highest this robot ever made (its store
        says), so a restarted robot never reuses a submap id."""
        from agent.slam import LocalSlam, LocalSlamOptions

        slam = LocalSlam(robot=self.id, options=LocalSlamOptions(),
                         datum=tuple(self.cfg.fleet.datum))
        first = self._own_seq_floor + 1
        if first > 0:
            # LocalSlam has no first-sequence option yet; its open submap is numbered by
            # ``_seq`` (see agent/slam/frontend.py), which nothing has used before the first
            # reading, so renumbering here is safe. Asked the front-end owner for an option.
            slam._seq = first
            log.info("%s: resuming submap numbering at %d", self.id, first)
        return slam

    async def _sensor_loop(self) -> None:
        source = open_source(self.cfg.sensors)
        if source is None:
            self.sensors_done = True
            return
        self.slam = self._make_slam()
        sim_paced = self.cfg.clock.kind == "sim" and self.cfg.sensors.source == "sim"
        offset: float | None = 0.0 if sim_paced else None
        resume_after = self.clock.now() if sim_paced else -np.inf
        next_traj = -np.inf
        next_pose = -np.inf
        pose_period = (1.0 / self.cfg.cycle.pose_rate_hz if self.cfg.cycle.pose_rate_hz > 0
                       else np.inf)
        slice_start = time.perf_counter()
        for reading in source:
            if reading.stamp < resume_after - 0.05:
                continue  # restarted mid-run: the robot's sensors were off while it was down
            if offset is None:
                offset = self.clock.now() - reading.stamp
            due = reading.stamp + offset
            if due > self.clock.now():
                await self.clock.sleep_until(due)
                slice_start = time.perf_counter()
            elif time.perf_counter() - slice_start > SLICE_S:
                await asyncio.sleep(0)  # behind the clock: still let the loop send and receive
                slice_start = time.perf_counter()
            if self._stop.is_set():
                return
            for event in self.slam.add(reading):
                self._produce(event)
            self._release_held()
            if reading.stamp >= next_traj or reading.stamp >= next_pose:
                sid, local = self.slam.current_pose()
                if reading.stamp >= next_traj:
                    self.trajectory.append((float(reading.stamp), sid.robot, int(sid.seq),
                                            *map(float, local)))
                    next_traj = reading.stamp + TRAJECTORY_PERIOD_S
                if reading.stamp >= next_pose:
                    self._publish_pose(sid, np.asarray(local, dtype=np.float64))
                    next_pose = reading.stamp + pose_period
        for event in self.slam.finish():  # close the last submap: no more scans will come
            self._produce(event)
        self._release_held(force=True)
        self.sensors_done = True
        self.sensors_done_at = self.clock.now()
        log.info("%s: sensor source finished at t=%.1f", self.id, self.sensors_done_at)

    def _publish_pose(self, sid: SubmapId, local: np.ndarray) -> None:
        """Send where the robot is, at most at the pose rate, and only if it moved (see
        :data:`POSE_MIN_MOVE_M`) or :data:`POSE_HEARTBEAT_S` passed: in the small demo one
        robot stands still for 53 of its 154 s, and an unchanged pose tells the fleet nothing
        a heartbeat every few seconds does not.

        No global pose: no receiver reads it (each agent composes its own estimate of the
        submap's pose with ``pose``), and it was 40 of a pose message's 196 bytes."""
        now = self.clock.now()
        if self._last_pose is not None:
            t, last_sid, last = self._last_pose
            moved = float(np.hypot(*(local[:2] - last[:2])))
            turned = abs(float(wrap_angle(local[2] - last[2])))
            if (last_sid == sid and moved < POSE_MIN_MOVE_M and turned < POSE_MIN_TURN_RAD
                    and now - t < POSE_HEARTBEAT_S):
                self.poses_skipped += 1
                return
        self._last_pose = (now, sid, np.array(local, dtype=np.float64))
        # the envelope's stamp is the pose's: the body then carries neither it nor the robot
        self._emit(robot_pose_message(self.fleet, self.id, sid, local, now), stamp=now)

    # --- mapbuilder cycle -------------------------------------------------------------------

    async def _cycle_loop(self) -> None:
        period = 1.0 / self.cfg.cycle.rate_hz
        next_t = self.clock.now()
        map_period = 1.0 / self.cfg.cycle.map_rate_hz if self.cfg.cycle.map_rate_hz > 0 else None
        while not self._stop.is_set():
            next_t += period
            await self.clock.sleep_until(next_t)
            if self.clock.now() - next_t > 5 * period:
                next_t = self.clock.now()  # fell far behind: skip, don't burst
            now = self.clock.now()
            res = self.cycle.step(now, match=False)
            for sid, pose, epoch in res.lockdowns:
                self._emit(lockdown_message(self.fleet, sid, pose, epoch, now), stamp=now)
            if self.cycle.options.matcher and time.perf_counter() >= self._matcher_free_at:
                await self._match_in_thread(res)
            build_s = 0.0
            if map_period is not None and now - self._last_map_build >= map_period:
                t0 = time.perf_counter()
                self.global_map()
                build_s = time.perf_counter() - t0
                self._last_map_build = now
            self.cycle_log.append({
                "t": now, "optimize_s": res.optimize_s, "match_s": res.match_s,
                "build_s": build_s, "iterations": res.iterations,
                "matches_tried": res.matches_tried, "matches": len(res.matches),
                "lockdowns": len(res.lockdowns), "nodes": len(self.graph.graph),
            })
            self.reject_log.tick()
            await asyncio.sleep(0)

    async def _match_in_thread(self, res) -> None:
        """Run one matching pass in a worker thread on a snapshot of the graph (the loop keeps
        receiving and sending meanwhile), then hold the matcher off long enough to keep its
        duty cycle."""
        snap = self.cycle.snapshot()
        t0 = time.perf_counter()
        tried, found = await asyncio.to_thread(self.cycle.match, snap, self.clock.now())
        spent = time.perf_counter() - t0
        res.match_s += spent
        res.matches_tried += tried
        for t, s, z, info, score in found:
            now = self.clock.now()
            self._emit(match_message(self.fleet, self.id, t, s, z, info, score, now),
                       stamp=now)
            res.matches.append((t, s, z, info, score))
        duty = self.cycle.options.matcher_duty
        self._matcher_free_at = time.perf_counter() + spent * (1.0 - duty) / duty

    # --- queries ----------------------------------------------------------------------------

    def global_map(self):
        """The fused global map at the current poses (cached until the graph changes)."""
        version = (self.graph.version, len(self.graph.submaps),
                   sum(sm.revision for sm in self.graph.submaps.values()))
        if self._map_cache is None or self._map_cache[0] != version:
            if self._builder is None:
                from agent.mapbuilder.builder import BuilderOptions, MapBuilder

                self._builder = MapBuilder(BuilderOptions(), datum=tuple(self.cfg.fleet.datum))
            self._map_cache = (version, render_map(self.graph, self._builder))
            if self.web is not None:
                self.web.map_rebuilt(self._map_cache[1])
        return self._map_cache[1]

    async def _q_digest(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """What this agent holds (``?compact=1`` for count and hash only; ``?prefix=``): the
        same digest resync compares, so users and peers see one definition of it."""
        return await self.resync.digest_handler(key, params)

    async def _q_graph(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        snap = graph_snapshot(self.graph, self.id, self.clock.now(), self.is_master,
                              self.robot_poses)
        snap["sensors_done"] = self.sensors_done
        if params.get("summary", "") in ("1", "true"):
            # counts only: cheap enough to poll without eating the agent's send budget
            snap.pop("nodes")
            snap.pop("edges")
        else:
            snap["stats"] = self.stats()
        return [(key, json.dumps(snap).encode())]

    async def _q_map(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        from agent.runtime.queries import map_reply

        if not any(sid in self.graph.graph for sid in self.graph.submaps):
            return []  # nothing placed yet: no map to give
        return [(key, map_reply(self.global_map(), params))]

    # --- reporting --------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        ts = self.transport.stats() if self.transport is not None else {}
        return {"transport": _jsonable(ts), "rejects": dict(self.rejects),
                "applied": self.applied, "clock": self.clock.now(),
                "open_revisions": {"published": self.open_revisions_published,
                                   "superseded": self.open_revisions_superseded,
                                   "unchanged": self.open_revisions_unchanged,
                                   "changed_cells": self.revision_changes},
                "delta_grids": {**self.deltas, "full": dict(self.deltas["full"])},
                "poses_skipped": self.poses_skipped,
                "emitted": {k: {"messages": m, "bytes": b} for k, (m, b) in
                            sorted(self.emitted.items())},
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


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(getattr(k, "name", k)): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, int | float | str | bool) or x is None:
        return x
    if hasattr(x, "_asdict"):
        return _jsonable(x._asdict())
    if hasattr(x, "__dataclass_fields__"):
        return _jsonable({k: getattr(x, k) for k in x.__dataclass_fields__})
    return str(x)


def run_agent(cfg: AgentConfig, agent_class: type[Agent] = Agent) -> int:
    """Run one agent until SIGTERM or SIGINT; returns the process exit code.

    ``agent_class`` lets a test harness run a subclass (the load fleet's synthetic robots)
    through the same start-up and signal handling."""

    if cfg.clock.kind == "sim" and cfg.clock.start_wall is None:
        log.warning("%s: simulated clock without clock.start_wall: its time starts now and is "
                    "not shared with other agents (launch with --clock-start, or use "
                    "deploy/launch.py --sim-start-delay)", cfg.agent.id)

    async def main() -> None:
        agent = agent_class(cfg)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, agent.stop)
        await agent.run()

    asyncio.run(main())
    return 0
