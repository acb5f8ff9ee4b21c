"""What the console shows, read from the agent it runs in: the constraint graph (edges by
class, lockdowns, switched-off constraints), each robot's pose and path, the fault rules.

Plain JSON-ready views built on the agent's event loop; the robots' poses and paths are kept
here from the ``RobotPose`` messages the agent applies (the fleet graph holds only submaps), as
(submap, pose in submap) samples, so a path follows every optimisation of its submaps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.geometry import compose
from agent.runtime.fleet_graph import FleetGraph
from protocol.submap import SubmapId


@dataclass(frozen=True, slots=True)
class StateOptions:
    path_samples: int = 4000
    """Most pose samples kept per robot (about an hour at 1 Hz)."""
    path_points: int = 1500
    """Most path points sent per robot (evenly decimated)."""


def edge_classes(graph: FleetGraph) -> dict[str, str]:
    """Class of every relative constraint held: ``odometry``, ``operator``, ``join`` (a match
    that joined two pieces of the graph not yet linked) or ``loop`` (a match inside one piece).

    Odometry links first (a robot's own chain), then the other constraints in the order this
    agent received them: a match whose ends were in different pieces when it came is a join."""
    parent: dict[SubmapId, SubmapId] = {}

    def find(a: SubmapId) -> SubmapId:
        parent.setdefault(a, a)
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    out: dict[str, str] = {}
    rels = list(graph.relatives.values())
    for r in rels:
        if r.kind == "odometry" and graph.enabled(r.id):
            parent[find(r.frm)] = find(r.to)
            out[r.id] = "odometry"
    for r in rels:
        if r.kind == "odometry":
            out[r.id] = "odometry"
            continue
        a, b = find(r.frm), find(r.to)
        if r.kind == "match":
            out[r.id] = "join" if a != b else "loop"
        else:
            out[r.id] = r.kind
        if graph.enabled(r.id):
            parent[a] = b
    return out


def graph_view(graph: FleetGraph) -> dict[str, Any]:
    """Nodes (placed submaps), relative edges with their class, unary operator constraints,
    switched-off constraints."""
    poses = graph.poses()
    index = {sid: i for i, sid in enumerate(poses)}
    nodes = []
    for sid, p in poses.items():
        sm = graph.submaps.get(sid)
        nodes.append({"id": f"{sid.robot}/{sid.seq}", "robot": sid.robot, "seq": int(sid.seq),
                      "pose": [round(float(v), 4) for v in p],
                      "locked": sid in graph.lockdowns,
                      "closed": bool(sm.closed) if sm is not None else False})
    classes = edge_classes(graph)
    edges = []
    for r in graph.relatives.values():
        if r.frm not in index or r.to not in index:
            continue  # not placed yet
        edges.append({"id": r.id, "kind": r.kind, "class": classes.get(r.id, r.kind),
                      "frm": index[r.frm], "to": index[r.to], "enabled": graph.enabled(r.id)})
    fixes = [{"id": p.id, "submap": f"{p.node.robot}/{p.node.seq}",
              "pose": [round(float(v), 4) for v in p.z], "enabled": graph.enabled(p.id)}
             for p in graph.priors.values() if p.kind == "operator"]
    counts: dict[str, int] = {}
    for c in classes.values():
        counts[c] = counts.get(c, 0) + 1
    return {"nodes": nodes, "edges": edges, "fixes": fixes, "classes": counts,
            "lockdowns": len(graph.lockdowns), "gps": sum(p.kind == "gps"
                                                          for p in graph.priors.values()),
            "disabled": sorted(k for k, (on, _) in graph.switches.items() if not on)}


class Robots:
    """Each robot's latest pose message and its recent (submap, local pose) samples."""

    def __init__(self, options: StateOptions | None = None) -> None:
        self.options = options or StateOptions()
        self._samples: dict[str, deque[tuple[int, float, float, float, float]]] = {}

    def add(self, robot: str, seq: int, local: tuple[float, float, float], stamp: float) -> None:
        q = self._samples.setdefault(robot, deque(maxlen=self.options.path_samples))
        if q and q[-1][4] >= stamp:
            return  # late or duplicate
        q.append((int(seq), float(local[0]), float(local[1]), float(local[2]), float(stamp)))

    def view(self, graph: FleetGraph, paths: bool = True) -> dict[str, Any]:
        """Per robot: current fleet-frame pose (None until its submap is placed), stamp, and
        (with ``paths``) the path in the fleet frame, each sample placed with its submap's
        current pose."""
        poses = graph.poses()
        out = {}
        for robot, q in self._samples.items():
            if not paths:  # the newest sample only
                seq, x, y, t, stamp = q[-1]
                p = poses.get(SubmapId(robot, seq))
                pose = (None if p is None else [round(float(v), 4) for v in compose(
                    np.asarray(p, dtype=np.float64), np.array([x, y, t]))])
                out[robot] = {"pose": pose, "submap": f"{robot}/{seq}", "stamp": stamp}
                continue
            a = np.asarray(q, dtype=np.float64)
            seqs = a[:, 0].astype(np.int64)
            world = np.full((len(a), 3), np.nan)
            for s in np.unique(seqs):  # per submap, not per sample
                p = poses.get(SubmapId(robot, int(s)))
                if p is not None:
                    m = seqs == s
                    world[m] = compose(np.asarray(p, dtype=np.float64), a[m, 1:4])
            ok = np.isfinite(world[:, 0])
            path = world[ok]
            if len(path) > self.options.path_points:
                keep = np.linspace(0, len(path) - 1, self.options.path_points).round()
                path = path[keep.astype(np.int64)]
            last = world[-1]
            out[robot] = {
                "pose": [round(float(v), 4) for v in last] if np.isfinite(last[0]) else None,
                "submap": f"{robot}/{int(seqs[-1])}", "stamp": float(a[-1, 4]),
                "path": np.round(path[:, :2], 3).tolist(),
            }
        return out


def fault_view(plan, agent_id: str, now: float) -> list[dict[str, Any]]:
    """Every rule of this agent's fault plan, with whether it is active at clock ``now``."""
    if plan is None:
        return []
    rules: list[dict[str, Any]] = []

    def window(r) -> dict[str, Any]:
        end = None if not np.isfinite(r.end_s) else float(r.end_s)
        return {"start_s": float(r.start_s), "end_s": end, "active": bool(r.active(now))}

    for r in plan.link_down:
        rules.append({"kind": "link_down", "what": f"{r.agent} cut off", **window(r),
                      "agents": [r.agent]})
    for r in plan.partition:
        what = " | ".join(",".join(g) for g in r.groups)
        rules.append({"kind": "partition", "what": what, **window(r),
                      "agents": sorted({a for g in r.groups for a in g})})
    for r in plan.drop:
        rules.append({"kind": "drop", "what": f"{r.fraction:.0%} lost"
                      + (f" on {','.join(r.agents)}" if r.agents else ""), **window(r),
                      "agents": list(r.agents)})
    for r in plan.bandwidth_cap:
        rules.append({"kind": "bandwidth_cap", "what": f"{r.bps / 1000:g} kbit/s"
                      + (f" for {r.agent}" if r.agent else ""), **window(r),
                      "agents": [r.agent] if r.agent else []})
    return rules


def link_state(transport, agent_id: str, peer: str, now: float) -> str:
    """``up`` (a member now), ``cut off`` (a fault rule separates it from this agent now) or
    ``lost`` (not reachable)."""
    if transport is None:
        return "lost"
    faults = getattr(transport, "faults", None)
    if faults is not None and not faults.reachable(agent_id, peer, now):
        return "cut off"
    return "up" if peer in transport.members() else "lost"
