"""The agent's publish policy: what of its own output goes on the wire, and when.

Three rules, each saving radio bytes without losing anything (everything is stored first, and
resync serves the store): an open submap's revision is held for :data:`OPEN_REVISION_HOLD_S`
(the close usually supersedes it) and skipped when it changed fewer than
:data:`MIN_CHANGED_CELLS` cells; a grid revision goes as a delta against the one published
before it only when every peer surely holds that one; a robot pose that barely moved waits
for the :data:`POSE_HEARTBEAT_S` heartbeat. Why, with the measurements: docs/agent.md
("Traffic"). Pure bookkeeping on the caller's clock times: no I/O.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.geometry import wrap_angle
from protocol import envelope, grid_delta, registry
from protocol.messages import Message, SubmapGrid
from protocol.submap import Submap, SubmapId

log = logging.getLogger("agent.runtime.agent")

#: clock seconds an open submap's revision waits before it is published; 0 publishes at once
OPEN_REVISION_HOLD_S = 2.0
#: an open revision changing fewer cells (occupancy or vertical) than this since the last one
#: produced is skipped: 100 cells = 1 m^2 at 10 cm
MIN_CHANGED_CELLS = 100
#: a robot pose that moved less than this (metres) and turned less than POSE_MIN_TURN_RAD in
#: the same submap since the last one sent is skipped, unless POSE_HEARTBEAT_S clock seconds
#: passed since then
POSE_MIN_MOVE_M = 0.05
POSE_MIN_TURN_RAD = float(np.deg2rad(1.0))
POSE_HEARTBEAT_S = 5.0

Pending = list[tuple[Any, bytes]]  # (Outgoing, stored envelope) of one held revision


class PublishPolicy:
    """Hold, delta choice and pose heartbeat for one agent (see the module docstring)."""

    def __init__(self, agent_id: str, delta_grids: bool = True, grid_level: int = 15) -> None:
        self.agent_id = agent_id
        self.delta_grids = delta_grids
        self.grid_level = grid_level
        self._held: dict[SubmapId, tuple[float, Pending]] = {}
        self._last_cells: dict[SubmapId, Submap] = {}  # the last revision produced, per open
        self._last_pose: tuple[float, SubmapId, np.ndarray] | None = None  # the last one sent
        #: per open submap, the last revision published and who was reachable then
        self._live_grids: dict[SubmapId, tuple[Submap, frozenset[str]]] = {}
        self.open_revisions_superseded = 0
        self.open_revisions_published = 0
        self.open_revisions_unchanged = 0
        self.revision_changes: list[int] = []  # cells each later open revision changed
        self.poses_skipped = 0
        #: delta grids: sent (count, bytes, what the full grids would have cost), why a
        #: revision with a published base still went full, deltas received and resolved, and
        #: deltas received without their base (left to resync, which brings the full grid)
        self.deltas: dict[str, Any] = {"sent": 0, "bytes": 0, "full_bytes": 0,
                                       "full": Counter(), "resolved": 0, "no_base": 0}
        #: what went out, by cause (the registry's ``cause``): ``[messages, bytes]``
        self.emitted: dict[str, list[int]] = {}

    def count_sent(self, body: Message, nbytes: int) -> None:
        """Tally a published body by cause (``grid_open``/``grid_closed``, ``SubmapMeta``,
        ``constraint:<kind>``, ``RobotPose``, ``Lockdown``): beside the transport's per-kind
        counts of what went out, the report says where the bytes go and why."""
        row = self.emitted.setdefault(registry.row_for(body).cause(body), [0, 0])
        row[0] += 1
        row[1] += nbytes

    # --- open revisions ---------------------------------------------------------------------

    def worth_sending(self, submap: Submap) -> bool:
        """Does this open revision change at least :data:`MIN_CHANGED_CELLS` cells since the
        last one produced? (A robot standing still renders the same cells every 5 s; such a
        revision is not produced at all, since the next one or the close carries everything.)"""
        last = self._last_cells.get(submap.id)
        if last is None or last.occupancy.shape != submap.occupancy.shape:
            return True
        changed = int(np.count_nonzero(last.occupancy != submap.occupancy)
                      + np.count_nonzero(last.vertical != submap.vertical))
        self.revision_changes.append(changed)
        if changed < MIN_CHANGED_CELLS:
            self.open_revisions_unchanged += 1
            return False
        return True

    def produced(self, submap: Submap) -> None:
        """A revision of ``submap`` was produced: it replaces any held older one."""
        sid = submap.id
        self._last_cells[sid] = submap
        if submap.closed:
            self._last_cells.pop(sid, None)
        if self._held.pop(sid, None) is not None:
            self.open_revisions_superseded += 1

    def should_hold(self, submap: Submap) -> bool:
        return not submap.closed and OPEN_REVISION_HOLD_S > 0

    def hold(self, sid: SubmapId, now: float, pending: Pending) -> None:
        """Keep ``pending`` (stored already) until :data:`OPEN_REVISION_HOLD_S` passed."""
        self._held[sid] = (now + OPEN_REVISION_HOLD_S, pending)

    def release(self, now: float, force: bool = False) -> list[Pending]:
        """The held revisions whose hold is over (all with ``force``), to publish now."""
        out = []
        for sid in [s for s, (due, _) in self._held.items() if force or due <= now]:
            out.append(self._held.pop(sid)[1])
            self.open_revisions_published += 1
        return out

    # --- delta grids ------------------------------------------------------------------------

    def live_grid(self, grid: SubmapGrid, full_data: bytes, members: frozenset[str],
                  holding: bool, grids_queued: Callable[[], bool],
                  signer: envelope.Signer | None) -> bytes:
        """What goes on the wire for this grid revision: ``full_data`` (the stored envelope),
        or a delta against the revision of the same submap published before it.

        A receiver that missed the base refuses the delta (resync brings the full grid), so a
        delta goes only when the base has surely left this agent and every peer reachable now
        was reachable then: the transport is not ``holding``, no grid waits in its queue (a base
        still queued would be replaced by its own delta), and no member (re)joined since."""
        sid = grid.id
        published = self._live_grids.pop(sid, None)
        if not grid.closed:  # a closed revision is the last: nothing will be a delta of it
            self._live_grids[sid] = (grid.to_submap(), members)
        if published is None or not self.delta_grids:
            return full_data
        base, members_then = published
        why = None
        if holding:
            why = "holding"
        elif grids_queued():
            why = "queued"
        elif not members <= members_then:
            why = "joined"
        try:
            delta = None if why else grid_delta.make_delta(grid, base, self.grid_level)
            data = b"" if delta is None else envelope.encode_delta(full_data, delta,
                                                                   signer=signer)
        except Exception as err:  # noqa: BLE001 - a delta is an optimisation: never fatal
            log.warning("%s: delta of grid %s failed, sent in full: %r", self.agent_id, sid, err)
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

    # --- robot poses ------------------------------------------------------------------------

    def pose_due(self, sid: SubmapId, local: np.ndarray, now: float) -> bool:
        """Send this pose? Only if it moved (:data:`POSE_MIN_MOVE_M`, :data:`POSE_MIN_TURN_RAD`),
        changed submap, or :data:`POSE_HEARTBEAT_S` passed since the last one sent."""
        if self._last_pose is not None:
            t, last_sid, last = self._last_pose
            moved = float(np.hypot(*(local[:2] - last[:2])))
            turned = abs(float(wrap_angle(local[2] - last[2])))
            if (last_sid == sid and moved < POSE_MIN_MOVE_M and turned < POSE_MIN_TURN_RAD
                    and now - t < POSE_HEARTBEAT_S):
                self.poses_skipped += 1
                return False
        self._last_pose = (now, sid, np.array(local, dtype=np.float64))
        return True

    def stats(self) -> dict[str, Any]:
        return {"open_revisions": {"published": self.open_revisions_published,
                                   "superseded": self.open_revisions_superseded,
                                   "unchanged": self.open_revisions_unchanged,
                                   "changed_cells": self.revision_changes},
                "delta_grids": {**self.deltas, "full": dict(self.deltas["full"])},
                "poses_skipped": self.poses_skipped,
                "emitted": {k: {"messages": m, "bytes": b} for k, (m, b) in
                            sorted(self.emitted.items())}}
