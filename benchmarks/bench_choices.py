"""``magicmap bench choices``: the figures behind the wire and store defaults, measured on what
one simulated robot produces (scenario ``small``, robot r1, 150 s of robot time through its
front-end), each beside the alternative it was chosen over, in the same run:

- the grid zstd level (``agent.runtime.codec.GRID_ZSTD_LEVEL``): bytes and ms per grid
  revision at levels 3, 9, 15 and 19;
- 2-bit trinary packing of the occupancy (``protocol.channels.pack_trinary``) vs raw;
- delta grids (``protocol.grid_delta``): each revision after the first of a submap as a delta
  against the one before, vs the same revisions in full;
- packed digests (``protocol.digest.Digest.packed_of``): the robot's bucket listed vs packed;
- the store's ``synchronous="NORMAL"`` (``agent.store.Store``) vs ``FULL``: ms per put.

    magicmap bench choices [--scenario small] [--robot r1] [--duration 150]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from agent.runtime.codec import GRID_ZSTD_LEVEL, event_messages
from agent.sim import FleetSimulator, load_scenario
from agent.slam import LocalSlam, LocalSlamOptions, SubmapClosed, SubmapUpdated
from agent.store import Store
from benchmarks.common import machine
from protocol import envelope, grid_delta
from protocol.digest import Digest
from protocol.messages import SubmapGrid

LEVELS = (3, 9, GRID_ZSTD_LEVEL, 19)


def _revisions(scenario: str, robot: str, duration: float):
    """The robot's submap revisions in order, and every message its events turn into."""
    sc = load_scenario(scenario, seed=0)
    sim = FleetSimulator(sc, seed=0)
    slam = LocalSlam(robot, LocalSlamOptions(), datum=sc.datum)
    revisions, outgoing, opened = [], [], {}
    for rd in sim.readings(robot, duration):
        for ev in slam.add(rd):
            if isinstance(ev, SubmapUpdated | SubmapClosed):
                revisions.append(ev.submap)
            outgoing += event_messages("bench", robot, ev, rd.stamp, opened)
    for ev in slam.finish():
        if isinstance(ev, SubmapUpdated | SubmapClosed):
            revisions.append(ev.submap)
    return revisions, outgoing


def _levels(revisions) -> dict[int, dict[str, float]]:
    out = {}
    for level in LEVELS:
        t0 = time.perf_counter()
        sizes = [len(envelope.encode(SubmapGrid.from_submap(sm, level=level), "r1", i, 0.0))
                 for i, sm in enumerate(revisions)]
        ms = (time.perf_counter() - t0) * 1000.0 / len(revisions)
        out[level] = {"bytes": statistics.mean(sizes), "ms": ms}
    return out


def _packing(revisions) -> dict[str, float]:
    packed = [len(SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL).occupancy) for sm in revisions]
    raw = [len(SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL, pack=False).occupancy)
           for sm in revisions]
    return {"packed_bytes": sum(packed), "raw_bytes": sum(raw)}


def _deltas(revisions) -> dict[str, float]:
    full = delta = n = 0
    last: dict[Any, Any] = {}
    for sm in revisions:
        grid = SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL)
        base = last.get(sm.id)
        last[sm.id] = sm
        if base is None:
            continue
        d = grid_delta.make_delta(grid, base, GRID_ZSTD_LEVEL)
        size = len(envelope.encode(grid, "r1", 1, 0.0))
        full += size
        delta += size if d is None else min(size, len(envelope.encode(d, "r1", 1, 0.0)))
        n += 1
    return {"revisions": n, "full_bytes": full, "delta_bytes": delta}


def _digest(outgoing, fleet_prefix: str) -> dict[str, float]:
    entries = {o.key: i + 1 for i, o in enumerate(outgoing)}
    prefix = fleet_prefix
    listed = Digest.of("r1", 0.0, entries, prefix=prefix)
    packed = Digest.packed_of("r1", 0.0, entries, prefix=prefix)
    return {"items": len(entries),
            "listed_bytes": len(envelope.encode(listed, "r1", 1, 0.0)),
            "packed_bytes": len(envelope.encode(packed, "r1", 1, 0.0))}


def _store(outgoing, puts: int = 200) -> dict[str, float]:
    payloads = [(o.key, envelope.encode(o.body, "r1", i + 1, 0.0))
                for i, o in enumerate(outgoing[:puts])]
    out = {}
    for mode in ("NORMAL", "FULL"):
        with tempfile.TemporaryDirectory() as d, Store(Path(d) / "s.sqlite",
                                                       synchronous=mode) as st:
            t0 = time.perf_counter()
            for i, (key, data) in enumerate(payloads):
                st.put(key, i + 1, data)
            out[mode] = (time.perf_counter() - t0) * 1000.0 / len(payloads)
    return out


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="magicmap bench choices")
    ap.add_argument("--scenario", default="small")
    ap.add_argument("--robot", default="r1")
    ap.add_argument("--duration", type=float, default=150.0)
    a = ap.parse_args(argv)
    revisions, outgoing = _revisions(a.scenario, a.robot, a.duration)
    if not revisions:
        raise SystemExit(f"bench choices: robot {a.robot} made no submap in {a.duration} s")
    prefix = outgoing[0].key.split("/robots/")[0] + f"/robots/{a.robot}/"
    return {"machine": machine(), "scenario": a.scenario, "robot": a.robot,
            "duration_s": a.duration, "revisions": len(revisions),
            "submaps": len({sm.id for sm in revisions}),
            "levels": _levels(revisions), "packing": _packing(revisions),
            "deltas": _deltas(revisions), "digest": _digest(outgoing, prefix),
            "store_ms_per_put": _store(outgoing)}


def markdown(r: dict[str, Any]) -> str:
    lv, pk, dl, dg, st = r["levels"], r["packing"], r["deltas"], r["digest"], \
        r["store_ms_per_put"]
    chosen = lv[GRID_ZSTD_LEVEL]
    others = ", ".join(f"level {k}: {v['bytes'] / 1000:.2f} kB in {v['ms']:.1f} ms"
                       for k, v in lv.items() if k != GRID_ZSTD_LEVEL)
    def pct(part: float, whole: float) -> float:
        return 100.0 * (1.0 - part / whole) if whole else 0.0

    lines = [
        f"Scenario `{r['scenario']}`, robot {r['robot']}, {r['duration_s']:.0f} s of robot time: "
        f"{r['revisions']} grid revisions of {r['submaps']} submaps.", "",
        "| choice (code) | measured | alternative, same run |", "|---|---|---|",
        f"| grid zstd level {GRID_ZSTD_LEVEL} (`codec.GRID_ZSTD_LEVEL`) | "
        f"{chosen['bytes'] / 1000:.2f} kB in {chosen['ms']:.1f} ms per grid envelope | "
        f"{others} |",
        f"| 2-bit trinary packing (`channels.pack_trinary`) | occupancy "
        f"{pk['packed_bytes'] / 1000:.1f} kB ({pct(pk['packed_bytes'], pk['raw_bytes']):.0f} % "
        f"less) | raw {pk['raw_bytes'] / 1000:.1f} kB |",
        f"| delta grids (`protocol.grid_delta`), {dl['revisions']} later revisions | "
        f"{dl['delta_bytes'] / 1000:.1f} kB ({pct(dl['delta_bytes'], dl['full_bytes']):.0f} % "
        f"less) | in full {dl['full_bytes'] / 1000:.1f} kB |",
        f"| packed digest (`Digest.packed_of`), the robot's {dg['items']} items | "
        f"{dg['packed_bytes'] / 1000:.2f} kB | listed {dg['listed_bytes'] / 1000:.2f} kB |",
        f"| store `synchronous=\"NORMAL\"` (`agent.store`) | {st['NORMAL']:.2f} ms per put | "
        f"`FULL` {st['FULL']:.2f} ms per put |",
    ]
    return "\n".join(lines)
