"""Reading a finished fleet's stores and summaries: what the fault scenarios check and report.

All of it runs after the agents stopped (a store belongs to one process while it runs), on the
files they left: each agent's SQLite store (``agent.store.Store``; every revision's write time is
kept) and its ``.summary.json`` (graph snapshot, cycle log, transport stats).
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.store import Store
from agent.transport.resync import is_item
from protocol import envelope
from protocol.errors import DecodeError
from protocol.messages import SubmapGrid


@dataclass(frozen=True)
class Held:
    revision: int
    stored_at: float
    payload: bytes


def read_store(path: Path) -> dict[str, Held]:
    with Store(path) as st:
        return {it.key: Held(it.revision, it.stored_at, it.payload) for it in st.items()}


def read_stores(paths: dict[str, Path]) -> dict[str, dict[str, Held]]:
    return {a: read_store(p) for a, p in paths.items()}


def missing_items(stores: dict[str, dict[str, Held]]) -> dict[str, list[str]]:
    """Per agent: items (submaps, constraints, lockdowns, operator input) some other agent holds
    at a higher revision or that it lacks: empty lists everywhere = nothing lost anywhere."""
    best: dict[str, int] = {}
    for held in stores.values():
        for k, h in held.items():
            if is_item(k):
                best[k] = max(best.get(k, -1), h.revision)
    return {a: sorted(k for k, r in best.items() if k not in held or held[k].revision < r)
            for a, held in stores.items()}


def sequence_reuse(stores: dict[str, dict[str, Held]]) -> list[tuple[str, int]]:
    """(sender, seq) pairs that name two different envelopes anywhere in the fleet: a sender
    that handed out a number twice (e.g. after a crash). Should be empty."""
    seen: dict[tuple[str, int], set[bytes]] = defaultdict(set)
    for held in stores.values():
        for k, h in held.items():
            try:
                env = envelope.decode(h.payload, key_expr=k)
            except DecodeError:
                continue
            seen[(env.sender, env.seq)].add(hashlib.sha256(h.payload).digest())
    return sorted(k for k, v in seen.items() if len(v) > 1)


def closed_grids(held: dict[str, Held]) -> dict[tuple[str, int], float]:
    """Closed submaps an agent holds: (robot, seq) -> wall time its final grid was stored."""
    out = {}
    for k, h in held.items():
        if not k.endswith("/grid"):
            continue
        try:
            body = envelope.decode(h.payload, key_expr=k).body
        except DecodeError:
            continue
        if isinstance(body, SubmapGrid) and body.closed:
            out[(body.robot, body.seq)] = h.stored_at
    return out


def spread_latencies(stores: dict[str, dict[str, Held]], scale: float) -> list[float]:
    """Robot seconds from a closed submap's creation (stored by its robot) until the last agent
    stored it, per closed submap held by its origin."""
    grids = {a: closed_grids(h) for a, h in stores.items()}
    out = []
    for robot, own in grids.items():
        for sid, t0 in own.items():
            if sid[0] != robot:
                continue
            ts = [g.get(sid) for g in grids.values()]
            if any(t is None for t in ts):
                continue
            out.append((max(ts) - t0) * scale)
    return out


def percentiles(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p95": None, "max": None, "n": 0}
    a = np.asarray(xs)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": len(xs)}


def disagreement(summaries: dict[str, dict | None], master: str) -> tuple[float, float]:
    """Largest (metres, radians) difference of any agent's submap poses from the master's."""
    from agent.eval.fleet import max_disagreement

    graphs = {a: (s or {}).get("graph") for a, s in summaries.items()}
    return max_disagreement(graphs, master)


def produced_between(held: dict[str, Held], robot: str, t0_wall: float,
                     t1_wall: float) -> int:
    """Closed submaps of ``robot`` it stored (made) between two wall times."""
    return sum(1 for sid, t in closed_grids(held).items()
               if sid[0] == robot and t0_wall <= t < t1_wall)


def cycles_between(summary: dict | None, t0: float, t1: float) -> list[dict]:
    return [c for c in (summary or {}).get("cycles", []) if t0 <= c["t"] < t1]


def traffic(summaries: dict[str, dict | None], seconds: float) -> dict[str, dict[str, float]]:
    """Goodput sent per agent and class, kbit per robot second: bytes the transport published
    plus resync replies it served (each agent's transport counters; no protocol overhead)."""
    out: dict[str, dict[str, float]] = {}
    for a, s in summaries.items():
        classes = (((s or {}).get("stats") or {}).get("transport") or {}).get("classes", {})
        out[a] = {c: 8.0 * (v.get("sent_bytes", 0) + v.get("reply_bytes", 0)) / 1000.0
                  / max(seconds, 1e-9) for c, v in classes.items()}
    return out


def catch_up_after(stores: dict[str, dict[str, Held]], up_wall: float,
                   scale: float) -> dict[str, float | int | None]:
    """Robot seconds after a link returned (wall time ``up_wall``) until every agent held every
    submap that had been closed (by its robot) before then; None if some never arrived."""
    grids = {a: closed_grids(h) for a, h in stores.items()}
    target = {sid for a, g in grids.items() for sid, t in g.items()
              if sid[0] == a and t < up_wall}
    times = [g.get(sid) for g in grids.values() for sid in target]
    if any(t is None for t in times):
        return {"submaps": len(target), "after_s": None}
    return {"submaps": len(target), "after_s": max(0.0, max([up_wall, *times]) - up_wall) * scale}


def delivery_after_end(stores: dict[str, dict[str, Held]],
                       scale: float) -> dict[str, float | int | None]:
    """Robot seconds from the end (the last item's final revision first stored anywhere: the
    fleet's last production) until every agent held every item at its final revision; None
    when some agent never got one. The "every agent holds every item within N s of the end"
    of the router and load targets."""
    best: dict[str, int] = {}
    for held in stores.values():
        for k, h in held.items():
            if is_item(k):
                best[k] = max(best.get(k, -1), h.revision)
    first, last = [], []
    for k, rev in best.items():
        times = [held[k].stored_at for held in stores.values()
                 if k in held and held[k].revision == rev]
        if len(times) < len(stores):
            return {"items": len(best), "after_s": None}
        first.append(min(times))
        last.append(max(times))
    if not best:
        return {"items": 0, "after_s": None}
    return {"items": len(best), "after_s": max(0.0, max(last) - max(first)) * scale}


def lockdown_coverage(held: dict[str, Held]) -> tuple[int, int]:
    """(closed submaps, closed submaps with a master lockdown) in one agent's store."""
    closed = set(closed_grids(held))
    locked = set()
    for k in held:
        parts = k.split("/")
        if len(parts) == 6 and parts[2] == "master" and parts[3] == "lockdowns":
            locked.add((parts[4], int(parts[5])))
    return len(closed), len(closed & locked)
