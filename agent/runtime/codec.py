"""Between the front-end's events, the wire's messages and the fleet graph's inputs.

The front-end speaks in events (``agent.slam.events``), the fleet in protocol messages
(``protocol.messages``), and the pose graph in :class:`Relative`/:class:`Prior`. This module is
the one place that converts among them, so the three vocabularies stay apart. No I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from agent.slam.events import GpsPrior, OdometryConstraint, SubmapClosed, SubmapUpdated
from agent.transport import MessageClass
from protocol import registry
from protocol.messages import (
    Constraint,
    ConstraintSwitch,
    Lockdown,
    Message,
    RobotPose,
    SubmapGrid,
    SubmapMeta,
    constraint_id,
)
from protocol.submap import Submap, SubmapId

#: zstd level for grids: the radio, not the CPU, is what a robot runs short of (levels
#: compared in docs/BENCHMARKS.md, "choices")
GRID_ZSTD_LEVEL = 15


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One message to persist and publish: its key, body and priority class."""

    key: str
    body: Message
    cls: MessageClass


def _sym(info: np.ndarray) -> tuple[tuple[float, ...], ...]:
    a = np.asarray(info, dtype=np.float64)
    a = 0.5 * (a + a.T)  # the EKF's inverse is symmetric up to rounding; the wire checks exactly
    return tuple(tuple(float(v) for v in row) for row in a)


def _pose(z: np.ndarray) -> tuple[float, float, float]:
    return (float(z[0]), float(z[1]), float(z[2]))


def submap_messages(fleet: str, submap: Submap, opened: float) -> list[Outgoing]:
    """Meta (small, CONTROL) and grid (large, GRID, replacing a queued older revision)."""
    meta = SubmapMeta.from_submap(submap, opened=min(opened, submap.stamp))
    grid = SubmapGrid.from_submap(submap, level=GRID_ZSTD_LEVEL)
    return [Outgoing(registry.key_for(fleet, meta), meta, MessageClass.CONTROL),
            Outgoing(registry.key_for(fleet, grid), grid, MessageClass.GRID)]


def event_messages(fleet: str, origin: str, event: object, now: float,
                   opened: dict[SubmapId, float]) -> list[Outgoing]:
    """The messages a front-end event turns into (``opened`` remembers submap open stamps)."""
    if isinstance(event, SubmapUpdated | SubmapClosed):
        sm = event.submap
        first = opened.setdefault(sm.id, sm.stamp)
        return submap_messages(fleet, sm, first)
    if isinstance(event, OdometryConstraint):
        opened.setdefault(event.to, event.stamp or now)  # the new submap opens here
        cid = constraint_id("odometry", event.frm, event.to)
        body = Constraint(id=cid, kind="odometry", frm=event.frm, to=event.to,
                          z=_pose(event.z), information=_sym(event.information),
                          stamp=event.stamp or now, origin=origin)
        return [Outgoing(registry.key_for(fleet, body), body, MessageClass.CONTROL)]
    if isinstance(event, GpsPrior):
        cid = constraint_id("gps", event.submap)
        body = Constraint(id=cid, kind="gps", frm=event.submap, z=_pose(event.z),
                          information=_sym(event.information), stamp=event.stamp or now,
                          origin=origin)
        return [Outgoing(registry.key_for(fleet, body), body, MessageClass.CONTROL)]
    raise TypeError(f"unknown front-end event {type(event).__name__}")


def match_message(fleet: str, origin: str, target: SubmapId, source: SubmapId, z: np.ndarray,
                  information: np.ndarray, score: float, now: float) -> Outgoing:
    """A loop closure ``target -> source`` found by this agent's matcher (filed under target's
    robot, id by convention so two agents finding the same pair name it alike)."""
    cid = constraint_id("match", target, source)
    body = Constraint(id=cid, kind="match", frm=target, to=source, z=_pose(z),
                      information=_sym(information), stamp=now, origin=origin,
                      score=float(score))
    return Outgoing(registry.key_for(fleet, body), body, MessageClass.CONTROL)


def lockdown_message(fleet: str, sid: SubmapId, pose: np.ndarray, epoch: int,
                     now: float) -> Outgoing:
    body = Lockdown(robot=sid.robot, seq=sid.seq, pose=_pose(pose), epoch=epoch, stamp=now)
    return Outgoing(registry.key_for(fleet, body), body, MessageClass.CONTROL)


def robot_pose_message(fleet: str, robot: str, submap: SubmapId, pose: np.ndarray, now: float,
                       global_pose: np.ndarray | None = None) -> Outgoing:
    """Where ``robot`` is (its submap and the pose in it). ``global_pose`` is optional on the
    wire and the runtime leaves it out: no receiver reads it."""
    body = RobotPose(robot=robot, submap_seq=submap.seq, pose=_pose(pose), stamp=now,
                     global_pose=None if global_pose is None else _pose(global_pose))
    return Outgoing(registry.key_for(fleet, body), body, MessageClass.POSE)


def _apply_submap(graph: FleetGraph, body: SubmapGrid) -> bool:
    if body.is_delta:  # never stored; the receive path resolves deltas before this
        raise ValueError(f"grid {body.id} revision {body.revision} is an unresolved delta")
    return graph.add_submap(body.to_submap())


def _apply_constraint(graph: FleetGraph, body: Constraint) -> bool:
    if not body.active:
        return False
    if body.unary:
        return graph.add_prior(Prior(body.id, body.kind, body.frm, body.z_array(),
                                     body.information_array(), stamp=body.stamp))
    return graph.add_relative(Relative(body.id, body.kind, body.frm, body.to,  # type: ignore[arg-type]
                                       body.z_array(), body.information_array()))


def _apply_lockdown(graph: FleetGraph, body: Lockdown) -> bool:
    return graph.apply_lockdown(body.id, np.asarray(body.pose), body.epoch)


def _apply_switch(graph: FleetGraph, body: ConstraintSwitch) -> bool:
    """An operator turns a constraint off or back on (``FleetGraph.switch``)."""
    return graph.switch(body.constraint, body.enabled, body.revision)


#: the receiver's apply steps, by the name the registry's ``apply`` column gives
APPLY_STEPS: dict[str, Callable[[FleetGraph, Any], bool]] = {
    "submap": _apply_submap, "constraint": _apply_constraint, "lockdown": _apply_lockdown,
    "switch": _apply_switch,
}


def apply(graph: FleetGraph, body: Message) -> bool:
    """Apply a received or replayed message to the fleet graph; True if it changed anything.

    The registry's row for the body names the step (``protocol/registry.py``). Metas carry no
    cells and robot poses are not part of the static map: neither enters the graph. A retracted
    constraint (``active=False``) is ignored here; retraction is rare (operators) and removing
    an edge is left to the operator path.
    """
    try:
        step = registry.row_for(body).apply
    except ValueError:
        return False
    return False if step is None else APPLY_STEPS[step](graph, body)
