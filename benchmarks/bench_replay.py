"""Real logs end to end: replay the shared CARMEN logs and score them on the Kümmerle relations.

Each log (Intel, ACES) is replayed as one robot and, with ``--robots 3``, split into three robots
that start in unknown frames and must be joined by the matcher. Figures are printed beside the
published ones (``../shared/datasets/README.md``: Cartographer, Hess et al. 2016, and Graph
Mapping, Kümmerle et al. 2009) and beside the same run's odometry-only chain (the front-end's
submaps without loop closure: the "scan matching alone" baseline). Speed is data seconds per
wall second and per CPU second of this process (the machine is shared: CPU time is the figure
that does not depend on the others' load). Every replay uses the same profile.

    magicmap bench --json replay [--logs intel,aces] [--robots 1,3] [--duration S]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path
from typing import Any

from agent.replay.carmen_replay import replay_carmen, score
from agent.replay.profile import load_profile
from benchmarks.common import hotspot_table, hotspots, machine

TARGET_SPEED = 40.0  # issue 20: data seconds per wall second on the raw logs, 2 cores
PROFILE_SLICE_S = 300.0  # seconds of Intel replayed under the profiler

PUBLISHED = {
    # dataset: (Cartographer trans, rot deg, GM trans, rot deg, Cartographer data s / wall s)
    "intel": {"cartographer": (0.0229, 0.453), "graph_mapping": (0.031, 1.3),
              "scan_matching_alone_m": 0.220, "cartographer_speed": 2691 / 179},
    "aces": {"cartographer": (0.0375, 0.373), "graph_mapping": (0.044, 0.4),
             "scan_matching_alone_m": 0.173, "cartographer_speed": 1366 / 41},
}


def _datasets_dir() -> Path:
    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


def replay_one(log: str, robots: int, profile: str, duration: float | None,
               loop_closure: bool = True) -> dict[str, Any]:
    root = _datasets_dir()
    path = root / "carmen" / f"{log}.clf.gz"
    rel = root / "relations" / f"{log}.relations"
    if not path.exists() or not rel.exists():
        return {"missing": str(path)}
    prof = load_profile(profile)
    if not loop_closure:
        prof = dataclasses.replace(prof, max_local_tries=0, global_search=dataclasses.replace(
            prof.global_search, tries_per_submap=0))
    w0, c0 = time.perf_counter(), time.process_time()
    rep = replay_carmen(path, robots=robots, profile=prof, duration=duration)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    err = score(rep, rel)
    res = rep.result
    return {
        "log": log, "robots": robots, "loop_closure": loop_closure,
        "trans_err_mean": err.trans_mean, "trans_err_std": err.trans_std,
        "rot_err_mean_deg": err.rot_mean_deg, "rot_err_std_deg": err.rot_std_deg,
        "relations": err.n, "relations_unmatched": err.unmatched,
        "scans": res.scans, "log_scans": rep.log_scans, "submaps": len(res.submaps),
        "loop_closures": res.loop_closures, "inter_robot": res.inter_robot,
        "joined": len(res.components) == 1, "match_tries": res.match_tries,
        "data_s": rep.data_s, "wall_s": wall, "cpu_s": cpu,
        "speed_wall": rep.data_s / wall, "speed_cpu": rep.data_s / cpu,
        "stage_s": res.seconds, "load_avg": os.getloadavg()[0],
    }


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="bench replay")
    ap.add_argument("--logs", default="intel,aces")
    ap.add_argument("--robots", default="1,3")
    ap.add_argument("--profile", default="carmen")
    ap.add_argument("--duration", type=float, default=None,
                    help="replay only the first S seconds of each log (quick checks)")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the odometry-only (no loop closure) baseline replays")
    a = ap.parse_args(argv)
    runs = []
    for log in a.logs.split(","):
        if not a.no_baseline:
            runs.append(replay_one(log, 1, a.profile, a.duration, loop_closure=False))
        for n in (int(x) for x in a.robots.split(",")):
            runs.append(replay_one(log, n, a.profile, a.duration))
    out = {"machine": machine(), "profile": a.profile, "duration": a.duration,
           "published": PUBLISHED, "runs": runs, "target_speed": TARGET_SPEED}
    intel = _datasets_dir() / "carmen" / "intel.clf.gz"
    slow = any(r.get("loop_closure") and r["speed_wall"] < TARGET_SPEED for r in runs)
    if slow and intel.exists():  # the profile is printed only beside a missed target
        out["profile_slice_s"] = PROFILE_SLICE_S
        out["hotspots"] = hotspots(lambda: replay_carmen(intel, profile=load_profile(a.profile),
                                                         duration=PROFILE_SLICE_S), top=8)
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Profile `{result['profile']}` for every log (`load` = 1-minute load average at the "
        "end of the replay: the machine is shared).",
        "",
        "Relations error (Kümmerle et al. 2009), mean ± std over the relations whose two scans "
        "have poses (every scan gets one); published figures from the datasets README.",
        "",
        "| log | robots | loop closure | trans. (m) | rot. (deg) | relations | Cartographer "
        "trans. / rot. | Graph Mapping trans. / rot. | submaps | closures (inter-robot) | "
        "joined | data s | wall s (x real time) | CPU s (x real time) | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        if "missing" in r:
            lines.append(f"| missing: {r['missing']} |" + " |" * 14)
            continue
        pub = result["published"][r["log"]]
        c, g = pub["cartographer"], pub["graph_mapping"]
        lines.append(
            f"| {r['log']} | {r['robots']} | {'yes' if r['loop_closure'] else 'no (baseline)'} "
            f"| {r['trans_err_mean']:.4f} ± {r['trans_err_std']:.4f} "
            f"| {r['rot_err_mean_deg']:.3f} ± {r['rot_err_std_deg']:.3f} "
            f"| {r['relations']} ({r['relations_unmatched']} unmatched) "
            f"| {c[0]} / {c[1]} | {g[0]} / {g[1]} | {r['submaps']} "
            f"| {r['loop_closures']} ({r['inter_robot']}) | {'yes' if r['joined'] else 'NO'} "
            f"| {r['data_s']:.0f} | {r['wall_s']:.1f} ({r['speed_wall']:.1f}x) "
            f"| {r['cpu_s']:.1f} ({r['speed_cpu']:.1f}x) | {r['load_avg']:.1f} |")
    if any(not r.get("joined", True) for r in result["runs"] if "missing" not in r):
        lines += ["", "A row with joined = NO: the robots were never joined, so their components "
                  "stay parked 10 km apart in the graph's frame and the relations error across "
                  "them is meaningless (it is the parking distance, not a mapping error)."]
    lines += ["", "Scan matching alone (Kümmerle 2009): Intel 0.220 m, Aces 0.173 m. "
              "Cartographer's speed: Intel 15x, Aces 33x real time on 6 cores."]
    return "\n".join(lines + _speed(result)) + "\n"


def _speed(result: dict[str, Any]) -> list[str]:
    """Where a replay's time goes (stages, then functions), against the speed target."""
    runs = [r for r in result["runs"] if "missing" not in r and r["loop_closure"]]
    if not runs:
        return []
    lines = ["", f"Speed target: >= {result['target_speed']:.0f}x real time (wall) on the raw "
             "logs. Where each replay's time went (the pipeline's own stage clocks, share of "
             "its total):", "", "| log | robots | x real time (wall / CPU) | front-end | "
             "matching | optimising |", "|---|---|---|---|---|---|"]
    for r in runs:
        st = r["stage_s"]
        total = max(st.get("total", 0.0), 1e-9)
        lines.append(f"| {r['log']} | {r['robots']} | {r['speed_wall']:.1f} / "
                     f"{r['speed_cpu']:.1f} | " + " | ".join(
                         f"{100 * st.get(k, 0.0) / total:.0f} %"
                         for k in ("frontend", "matching", "optimizing")) + " |")
    slow = [r for r in runs if r["speed_wall"] < result["target_speed"]]
    if slow and "hotspots" in result:
        lines += ["", f"**Missed on {len(slow)} of {len(runs)} replays** (wall; the CPU "
                  "figure is the one that does not depend on the machine's other load).", "",
                  hotspot_table(result["hotspots"],
                                f"Intel's first {result['profile_slice_s']:.0f} s"), "",
                  "Next step (from this profile): no single hotspot. The front-end (most of "
                  "the time, the stage table) is the ICP's correspondence queries, residual "
                  "rows and normal equations, the reference cloud's rebuilds and normals and "
                  "the grid insertion: some fifteen NumPy calls per scan on a few hundred "
                  "points each, where per-call overhead is much of the cost, so fewer and "
                  "larger calls per scan (one correspondence search per two Gauss-Newton "
                  "steps is already there; the normals and the grid insertion vectorised "
                  "over a batch of scans) is the first step. The matching share runs on the "
                  "same core as the front-end: a worker process for it, as the agent's own "
                  "matching cycle is apart from its front-end, would use the second core. "
                  "(`c_lexer` / `c_parser` are cffi reading wgpu's C header once, the GPU "
                  "context the matcher opens.)"]
    return lines
