"""The GCS back-end at MAGIC scale: a recorded 20-robot ``urban500`` hour, fed as fast as it goes.

``magicmap bench scale [--json] [--record] [--robots N] [--minutes M] [--match-every K]``

One real GCS :class:`agent.runtime.agent.Agent` (master, insecure, its own SQLite store) with
its transport replaced by a sink (nothing leaves the process): every recorded envelope enters by
the agent's live receive path (decode, store, fleet graph), and every second of robot time the
agent's own cycle runs (``MapbuilderCycle.step``: optimise, lockdowns, emitted through the
agent's persist-publish-apply path). Every ``--match-every`` cycles one matching pass runs on a
snapshot with the agent's own budget (counted in CPU time); every ``--build-every`` cycles the
agent's map is rebuilt (incremental, the agent's builder and tile cache); at each checkpoint
(every ``--checkpoint`` submaps) a full rebuild (tile cache dropped), the RSS and the store's
size are taken. The recording (``benchmarks/scale_fleet.py``) is cached under ``runs/scale/``.

Figures are reported against submap count (a table, ``runs/scale/scale.png``) with the growth
per 1000 submaps fitted over the checkpoints (least squares, computed).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGETS = {"optimizer_ms_p95": 20.0, "matches_per_cycle": 7.0, "builder_incremental_ms": 30.0,
           "builder_full_ms": 1000.0, "gcs_rss_mb_max": 400.0}
AT_SUBMAPS = 3000
WINDOW = ("opt_ms", "opt_wall_ms", "opt_full_ms", "match_s", "match_cpu_s", "tried", "accepted",
          "build_ms", "build_wall_ms", "feed_ms")
"""Per-cycle samples collected between checkpoints."""


def _args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="magicmap bench scale")
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--minutes", type=float, default=60.0, help="robot time recorded")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--match-every", type=int, default=20,
                    help="cycles between matching passes (each with the agent's budget)")
    ap.add_argument("--build-every", type=int, default=5,
                    help="cycles between incremental map builds")
    ap.add_argument("--checkpoint", type=int, default=500, help="submaps between checkpoints")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "scale",
                    help="where the recording is cached and the plot written")
    return ap.parse_args(argv)


class SinkTransport:
    """What the agent publishes goes nowhere (counted): the bench measures the back-end."""

    holding = frozenset()

    def __init__(self) -> None:
        self.published = 0

    def publish(self, key: str, data: bytes, cls, replace: bool = False) -> None:
        self.published += 1

    def members(self) -> list[str]:
        return []

    def stats(self) -> dict[str, Any]:
        return {}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def gcs_agent(store: Path, fleet: str):
    """A real GCS agent (master, insecure) with its store open and a sink for a transport."""
    from agent.config import parse_config
    from agent.runtime.agent import Agent
    from agent.store import Store

    cfg = parse_config({
        "fleet": {"name": fleet},
        "agent": {"id": "gcs", "role": "gcs", "master": True},
        "sensors": {"source": "none"},
        "store": {"path": str(store)},
        "clock": {"kind": "sim", "start_wall": time.time(), "scale": 1.0},
        "security": {"insecure": True},
    })
    agent = Agent(cfg)
    agent.store = Store(cfg.store.path)
    agent.transport = SinkTransport()
    return agent


def _p(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _row(agent, win: dict[str, list[float]], full: tuple[float, float], store: Path,
         fed: int) -> dict:
    g = agent.graph
    closed = sum(1 for sm in g.submaps.values() if sm.closed)
    match_s, tried = sum(win["match_cpu_s"]), sum(win["tried"])
    duty = agent.cycle.options.matcher_duty
    return {
        "submaps": closed, "nodes": len(g.graph),
        "constraints": len(g.relatives) + len(g.priors), "items": fed,
        "optimizer_ms_p50": _p(win["opt_ms"], 50), "optimizer_ms_p95": _p(win["opt_ms"], 95),
        "optimizer_wall_ms_p50": _p(win["opt_wall_ms"], 50),
        "optimizer_ms_max": _p(win["opt_ms"], 100),
        "optimizer_full_ms_p50": _p(win["opt_full_ms"], 50),
        "full_solves": len(win["opt_full_ms"]),
        "solves": len(win["opt_ms"]),
        "matcher_ms_per_pass": 1e3 * match_s / max(len(win["match_s"]), 1),
        # searches per cycle at 1x clock when the matcher takes its duty share of each second
        # (per CPU second of matcher time: the wall time of a shared machine is not its own)
        "matches_per_cycle": tried / match_s * duty * 1.0 if match_s > 0 else None,
        "matches_accepted": int(sum(win["accepted"])),
        "builder_incremental_ms": _p(win["build_ms"], 50),
        "builder_incremental_ms_p95": _p(win["build_ms"], 95),
        "builder_incremental_wall_ms": _p(win["build_wall_ms"], 50),
        "builder_full_ms": full[0], "builder_full_wall_ms": full[1],
        "matcher_wall_ms_per_pass": 1e3 * sum(win["match_s"]) / max(len(win["match_s"]), 1),
        "feed_ms_per_cycle": _p(win["feed_ms"], 50),
        "rss_mb": rss_mb(), "store_mb": store.stat().st_size / 2**20,
    }


def _full_build(agent) -> tuple[float, float]:
    """CPU and wall ms of a full map build (tile cache dropped), after a warm-up build."""
    agent.global_map()  # warm: the full build measures the render, not a first pipeline
    agent._builder.invalidate()
    agent._map_cache = None
    t0, c0 = time.perf_counter(), time.process_time()
    agent.global_map()
    return 1e3 * (time.process_time() - c0), 1e3 * (time.perf_counter() - t0)


def run(argv: list[str]) -> dict[str, Any]:
    from agent.runtime.codec import lockdown_message, match_message
    from benchmarks import scale_fleet
    from benchmarks.common import machine

    a = _args(argv)
    opts = scale_fleet.FleetOptions(robots=a.robots, minutes=a.minutes, seed=a.seed)

    def say(s: str) -> None:
        print(f"bench scale: {s}", file=sys.stderr, flush=True)

    path, rec = scale_fleet.recorded(opts, a.cache, say)
    say(f"recording {path} ({rec['submaps']} submaps, {rec['records']} items"
        f"{', cached' if rec['cached'] else ''})")
    tmp = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    store = tmp / "gcs.sqlite"
    agent = gcs_agent(store, rec["fleet"])
    # the passes' budget in CPU time of the process, as every figure here: counted in the wall
    # time of a shared machine, other people's load would eat it (and with it the searches)
    agent.cycle._matching_cycle().clock = time.process_time
    rss_start, load_start = rss_mb(), os.getloadavg()
    records = scale_fleet.read(path)
    pending = next(records, None)
    win: dict[str, list[float]] = {k: [] for k in WINDOW}
    rows, t, fed, next_check = [], 0.0, 0, a.checkpoint
    end = rec["robot_s"] + 5.0
    t_wall = time.perf_counter()
    cycle = 0
    while t < end:
        t += 1.0
        cycle += 1
        f0 = time.perf_counter()
        while pending is not None and pending[0] <= t:
            agent._on_sample(pending[1], pending[2])
            fed += 1
            pending = next(records, None)
        win["feed_ms"].append(1e3 * (time.perf_counter() - f0))
        c0 = time.process_time()
        res = agent.cycle.step(t, match=False)
        if res.optimized:  # CPU time of the step (optimise + lockdowns); wall beside it
            win["opt_ms"].append(1e3 * (time.process_time() - c0))
            win["opt_wall_ms"].append(1e3 * res.optimize_s)
            if not res.local:
                win["opt_full_ms"].append(win["opt_ms"][-1])
        for sid, pose, epoch in res.lockdowns:
            agent._emit(lockdown_message(agent.fleet, sid, pose, epoch, t), stamp=t)
        if cycle % a.match_every == 0:
            m0, mc0 = time.perf_counter(), time.process_time()
            tried, found = agent.cycle.match(agent.cycle.snapshot(), t)
            win["match_s"].append(time.perf_counter() - m0)
            win["match_cpu_s"].append(time.process_time() - mc0)
            win["tried"].append(tried)
            win["accepted"].append(len(found))
            for tg, src, z, info, score in found:
                agent._emit(match_message(agent.fleet, agent.id, tg, src, z, info, score, t),
                            stamp=t)
        if cycle % a.build_every == 0:
            b0, bc0 = time.perf_counter(), time.process_time()
            agent.global_map()
            win["build_ms"].append(1e3 * (time.process_time() - bc0))
            win["build_wall_ms"].append(1e3 * (time.perf_counter() - b0))
        closed = len(agent.graph.submaps)
        last_row = rows[-1]["submaps"] if rows else -1
        if closed >= next_check or (t + 1.0 >= end and closed != last_row):
            gc.collect()
            rows.append(_row(agent, win, _full_build(agent), store, fed))
            rows[-1]["robot_s"] = t
            rows[-1]["wall_s"] = time.perf_counter() - t_wall
            say(f"t={t:.0f} s: {_brief(rows[-1])}")
            win = {k: [] for k in win}
            next_check = closed + a.checkpoint
    wall = time.perf_counter() - t_wall
    agent.store.close()
    last = rows[-1]
    at = next((r for r in rows if r["submaps"] >= AT_SUBMAPS), last)
    out = {
        "machine": machine(), "recording": {k: v for k, v in rec.items() if k != "options"},
        "options": vars(a) | {"cache": str(a.cache)},
        "submaps": last["submaps"], "constraints": last["constraints"],
        "gcs_rss_mb_max": max(r["rss_mb"] for r in rows), "gcs_rss_mb_start": rss_start,
        "optimizer_ms_p95": last["optimizer_ms_p95"],
        "builder_incremental_ms": last["builder_incremental_ms"],
        "builder_full_ms": last["builder_full_ms"],
        "matches_per_cycle": last["matches_per_cycle"],
        "store_mb": last["store_mb"], "wall_s": wall, "robot_s": t,
        "cpu_s": time.process_time(), "load_start": load_start, "load_end": os.getloadavg(),
        "at_3000": at, "rows": rows, "per_1000_submaps": growth(rows),
        "published": agent.transport.published, "rejects": dict(agent.rejects),
    }
    out["plot"] = str(plot(rows, a.cache / "scale.png"))
    return out


def _brief(r: dict) -> str:
    return (f"{r['submaps']} submaps, {r['constraints']} constraints, opt p95 "
            f"{_f(r['optimizer_ms_p95'])} ms, match/cycle {_f(r['matches_per_cycle'])}, "
            f"build inc {_f(r['builder_incremental_ms'])} / full {_f(r['builder_full_ms'], 0)}"
            f" ms, RSS {r['rss_mb']:.0f} MB, store {r['store_mb']:.0f} MB")


GROWTH = ("optimizer_ms_p95", "matcher_ms_per_pass", "matches_per_cycle",
          "builder_incremental_ms", "builder_full_ms", "rss_mb", "store_mb", "feed_ms_per_cycle")


def growth(rows: list[dict]) -> dict[str, float | None]:
    """Least-squares slope of each figure per 1000 submaps over the checkpoints (computed)."""
    out: dict[str, float | None] = {}
    for k in GROWTH:
        pts = [(r["submaps"], r[k]) for r in rows if r.get(k) is not None]
        if len(pts) < 2:
            out[k] = None
            continue
        x, y = np.array(pts, dtype=float).T
        out[k] = float(np.polyfit(x / 1000.0, y, 1)[0])
    return out


def plot(rows: list[dict], path: Path) -> Path:
    """Four panels side by side (no text: the caption in the markdown names them): optimiser
    p95 ms, matches per cycle, builder incremental (dark) and full / 10 (light) ms, RSS MB;
    x from 0 to the last checkpoint's submaps, y from 0 to each panel's maximum."""
    from benchmarks.common import draw_series, write_png

    w, h, pad = 240, 160, 10
    img = np.full((h + 2 * pad, 4 * (w + pad) + pad, 3), 255, np.uint8)
    xs = np.array([r["submaps"] for r in rows], float)
    series = [[("optimizer_ms_p95", 1.0, (200, 40, 40))],
              [("matches_per_cycle", 1.0, (40, 120, 40))],
              [("builder_incremental_ms", 1.0, (40, 40, 200)),
               ("builder_full_ms", 0.1, (140, 140, 230))],
              [("rss_mb", 1.0, (120, 60, 160))]]
    for p, panel in enumerate(series):
        x0 = pad + p * (w + pad)
        img[pad:pad + h, x0] = img[pad + h - 1, x0:x0 + w] = 0
        top = max([max((r.get(k) or 0) * s for r in rows) for k, s, _ in panel] + [1e-9])
        for k, s, colour in panel:
            ys = np.array([(r.get(k) or 0) * s for r in rows], float)
            draw_series(img, (x0, pad), (w, h), xs, ys, max(xs.max(), 1), top, colour)
    return write_png(img, path)


def _f(v: Any, nd: int = 1) -> str:
    from benchmarks.common import fmt

    return fmt(v, nd, thousands=True)


def markdown(r: dict[str, Any]) -> str:
    from benchmarks.common import shown_path

    rec, at = r["recording"], r["at_3000"]
    L = [f"Recorded fleet: `urban500`, {rec['robots']} robots, {rec['robot_s'] / 60:.0f} min of "
         f"robot time: {rec['submaps']} submaps, {rec['constraints']} constraints in the "
         f"recording ({rec['robot_matches']} of them robot-side loop closures stood in from "
         f"truth + noise), {rec['records']} envelopes, {rec['bytes'] / 2**20:.1f} MiB "
         f"(`benchmarks/scale_fleet.py`). Fed to one GCS agent as fast as it takes them: "
         f"{r['robot_s']:.0f} s of robot time in {r['wall_s']:.0f} s wall, "
         f"{r.get('cpu_s', 0):.0f} s CPU (1-minute load average {r['load_start'][0]:.1f} at the "
         f"start, {r['load_end'][0]:.1f} at the end, on {os.cpu_count()} cores).", "",
         "CPU ms of the agent's process (wall ms in brackets; the machine is shared):", "",
         "| submaps | constraints | optimiser p50 / p95 / max (full solves: p50, count) | "
         "matcher ms per pass | matches per cycle (accepted in window) | builder incremental "
         "p50 / p95 | builder full | RSS MB | store MB |",
         "|---|---|---|---|---|---|---|---|---|"]
    for x in r["rows"]:
        L.append(f"| {x['submaps']} | {x['constraints']} | {_f(x['optimizer_ms_p50'])} / "
                 f"{_f(x['optimizer_ms_p95'])} / {_f(x.get('optimizer_ms_max'))} "
                 f"({_f(x.get('optimizer_wall_ms_p50'))}) (full: "
                 f"{_f(x.get('optimizer_full_ms_p50'))}, {x.get('full_solves')} of "
                 f"{x.get('solves')}) | {_f(x['matcher_ms_per_pass'], 0)} "
                 f"({_f(x.get('matcher_wall_ms_per_pass'), 0)}) | "
                 f"{_f(x['matches_per_cycle'])} ({x['matches_accepted']}) | "
                 f"{_f(x['builder_incremental_ms'])} / {_f(x['builder_incremental_ms_p95'])} "
                 f"({_f(x.get('builder_incremental_wall_ms'))}) | "
                 f"{_f(x['builder_full_ms'], 0)} ({_f(x.get('builder_full_wall_ms'), 0)}) | "
                 f"{x['rss_mb']:.0f} | {x['store_mb']:.0f} |")
    g = r["per_1000_submaps"]
    L += ["", "Growth per 1000 submaps (least-squares slope over the checkpoints, computed): " +
          ", ".join(f"{k} {_f(v, 2)}" for k, v in g.items()) + ".", "",
          f"| at {at['submaps']} submaps | measured | target |", "|---|---|---|"]
    checks = []
    for k, target in TARGETS.items():
        v = r["gcs_rss_mb_max"] if k == "gcs_rss_mb_max" else at.get(k)
        ok = v is not None and (v >= target if k == "matches_per_cycle" else v <= target)
        checks.append((k, ok))
        L.append(f"| `{k}` | {_f(v)} | {'>=' if k == 'matches_per_cycle' else '<='} {target:g}"
                 f"{'' if ok else ' **missed**'} |")
    L += ["", f"Plot: `{shown_path(r['plot'], ROOT)}` (panels: optimiser p95 ms; matches per "
          "cycle; builder "
          "incremental ms, dark, and full ms / 10, light; RSS MB; x = submaps).",
          f"RSS at start (agent built, nothing fed) {r['gcs_rss_mb_start']:.0f} MB. "
          "Matches per cycle = searches tried per second of matcher time x its duty share (the "
          "searches a 1 Hz cycle at 1x clock gets), computed; each pass's budget is counted in "
          "CPU time of the process. See docs/agent.md "
          "(\"Scale\") for the design these figures measure."]
    missed = [k for k, ok in checks if not ok]
    if missed:
        L += ["", f"**Missed: {', '.join(missed)}.**"]
    return "\n".join(L)
