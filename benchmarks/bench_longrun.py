"""The long mission: the 7-robot ``phase2long`` fleet (the ``phase2`` showground, every route
driven out and back, 1,302 s of robot time) run by ``magicmap demo``'s harness: GCS + robots
as separate processes over loopback Zenoh on one simulated clock.

Besides the demo's report it reads the master's whole graph every ``--every`` clock seconds
while the robots map, and computes from each the ATE the map had then: every robot's
trajectory up to that time, placed by the master's submap poses of that moment, against
ground truth. Beside it, from the same run's data, the GPS-average bound at that time (a
perfect map placed by the mean of every usable GPS fix up to then: what GPS allows). Both
curves go into a plot PNG under the run folder.

    magicmap bench longrun [--scenario phase2long] [--duration S] [--scale X] [--every S]

``--json`` ends with ``robot_s``, ``ate_m`` and ``gps_average_baseline`` (the end state's).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import draw_series, fmt, machine, shown_path, write_png

ROOT = Path(__file__).resolve().parents[1]
TARGET_ATE_M = 0.57  # the paper (against aerial imagery), issue 19: after 20 minutes
TARGET_AFTER_S = 1200.0


def _args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="magicmap bench longrun")
    ap.add_argument("--scenario", default="phase2long")
    ap.add_argument("--duration", type=float, default=None,
                    help="robot seconds (default: the scenario's whole routes)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="simulated seconds per wall second (7 front-ends on 2 cores: 1)")
    ap.add_argument("--every", type=float, default=60.0,
                    help="clock seconds between readings of the master's graph")
    return ap.parse_args(argv)


def run(argv: list[str]) -> dict[str, Any]:
    from agent.demo.demo import DemoOptions, run_demo
    from agent.sim import load_scenario

    a = _args(argv)
    sc = load_scenario(a.scenario)
    duration = float(a.duration or sc.duration)
    r = run_demo(DemoOptions(
        scenario=a.scenario, duration_s=duration, scale=a.scale, runs_dir=ROOT / "runs",
        settle_s=300.0, wall_limit_s=duration / a.scale + 1200.0, snapshot_every_s=a.every,
        progress=lambda s: print(s, file=sys.stderr, flush=True)))
    run_dir = Path(r["run_dir"])
    series = ate_series(sc, duration, r.get("snapshots") or [], run_dir)
    plot = draw_plot(series, run_dir / "ate_over_time.png")
    (run_dir / "ate_over_time.json").write_text(json.dumps(series))
    keep = ("wall_s", "realtime_factor", "sensors_finished_at_s", "ate_aligned_m",
            "ate_without_loop_closures_m", "ate_per_robot_m", "ate_split",
            "max_pose_disagreement_m", "all_agents_complete", "submaps", "constraints",
            "lockdowns", "converged_at_s", "converged_after_robots_s", "kbit_per_s_per_robot",
            "clock_scale", "map_quality", "trajectory_placed_fraction")
    out: dict[str, Any] = {"machine": machine(), "scenario": a.scenario, "every_s": a.every,
                           "run_dir": str(run_dir), "plot": str(plot), "series": series,
                           **{k: r.get(k) for k in keep}}
    at = [x for x in series if x["t"] >= TARGET_AFTER_S]
    out["ate_at_20_min_m"] = at[0]["ate_m"] if at else None
    out["robot_s"] = r.get("robot_seconds")
    out["ate_m"] = r.get("ate_m")
    out["gps_average_baseline"] = (r.get("gps_average_baseline") or {}).get("ate_m")
    return out


def _summaries(run_dir: Path) -> dict[str, Any]:
    out = {}
    for p in sorted((run_dir / "store").glob("*.summary.json")):
        out[p.name.removesuffix(".summary.json")] = json.loads(p.read_text())
    return out


def ate_series(sc, duration: float, snapshots: list[dict], run_dir: Path) -> list[dict]:
    """For each snapshot ``{"t", "nodes"}``: the ATE of the trajectories up to ``t`` placed by
    those poses, the GPS-average bound of the fixes up to ``t``, and the share of the samples
    up to ``t`` the master could place (a submap it had not heard of yet is not placed)."""
    from agent.demo.report import simulated_truth
    from agent.eval.fleet import ate, estimated_trajectories, gps_average_baseline

    fixes: dict = {}
    gt = simulated_truth(sc, sc.seed, duration, fixes)
    summaries = _summaries(run_dir)
    out = []
    for snap in snapshots:
        t = float(snap["t"])
        nodes = {"nodes": [{"robot": n[0], "seq": n[1], "pose": n[2:5]} for n in snap["nodes"]]}
        upto = {a: {**s, "trajectory": [row for row in s["trajectory"] if row[0] <= t]}
                for a, s in summaries.items() if s and s.get("trajectory")}
        est = estimated_trajectories(upto, nodes)
        total = sum(len(s["trajectory"]) for s in upto.values())
        placed = sum(len(v) for v in est.values())
        whole = ate(est, gt)[0] if est else None
        bound = gps_average_baseline({r: [f for f in fx if f.stamp <= t]
                                      for r, fx in fixes.items()}, gt, sc.datum)["ate_m"]
        out.append({"t": t, "ate_m": None if whole is None or not np.isfinite(whole) else whole,
                    "gps_average_baseline": bound, "submaps": len(snap["nodes"]),
                    "placed_fraction": placed / total if total else None})
    return out


def draw_plot(series: list[dict], path: Path) -> Path:
    """ATE (blue) and the GPS-average bound (grey) against robot time; the target (0.57 m,
    red) across, a vertical red line at 20 minutes, a light grid line every 0.5 m and every
    5 minutes. x from 0 to the last reading, y from 0 to the largest value (at least 1 m).
    No text: the caption in the markdown names the lines."""
    w, h, pad = 640, 320, 12
    img = np.full((h + 2 * pad, w + 2 * pad, 3), 255, np.uint8)
    pts = [(x["t"], x["ate_m"], x["gps_average_baseline"]) for x in series]
    t_max = max([p[0] for p in pts] + [TARGET_AFTER_S])
    y_max = max([v for p in pts for v in p[1:] if v is not None] + [1.0]) * 1.05

    def px(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cx = np.clip(pad + t / t_max * (w - 1), pad, pad + w - 1).astype(int)
        cy = np.clip(pad + h - 1 - y / y_max * (h - 1), pad, pad + h - 1).astype(int)
        return cx, cy

    for y in np.arange(0.5, y_max, 0.5):
        img[px(np.zeros(1), np.array([y]))[1][0], pad:pad + w] = (225, 225, 225)
    for t in np.arange(300.0, t_max, 300.0):
        img[pad:pad + h, px(np.array([t]), np.zeros(1))[0][0]] = (225, 225, 225)
    img[pad:pad + h, pad] = img[pad + h - 1, pad:pad + w] = 0
    img[px(np.zeros(1), np.array([TARGET_ATE_M]))[1][0], pad:pad + w] = (220, 40, 40)
    img[pad:pad + h, px(np.array([TARGET_AFTER_S]), np.zeros(1))[0][0]] = (220, 40, 40)
    for k, colour in ((2, (150, 150, 150)), (1, (30, 60, 200))):
        xy = np.array([(p[0], p[k]) for p in pts if p[k] is not None], float).reshape(-1, 2)
        draw_series(img, (pad, pad), (w, h), xy[:, 0], xy[:, 1], t_max, y_max, colour)
    return write_png(img, path)


def _f(v: Any, nd: int = 2) -> str:
    return fmt(v, nd)


def markdown(r: dict[str, Any]) -> str:
    at = r.get("ate_at_20_min_m")
    ok = at is not None and at <= TARGET_ATE_M
    L = [f"Scenario `{r['scenario']}`: GCS + 7 robots as separate processes over loopback "
         f"Zenoh, simulated clock at {_f(r.get('clock_scale'), 1)}x, "
         f"{_f(r['robot_s'], 0)} s of robot time in {_f(r.get('wall_s'), 0)} s wall. "
         f"Machine: {r['machine']}. The master's graph read every {_f(r['every_s'], 0)} s "
         "of robot time; each ATE is of the trajectories up to then, placed by the master's "
         "poses of that moment (the GPS-average bound: a perfect map placed by the mean of "
         "every usable fix up to then, same data).", "",
         "| robot s | submaps at master | samples placed | ATE (m) | GPS-average bound (m) |",
         "|---|---|---|---|---|"]
    for x in r["series"]:
        L.append(f"| {x['t']:.0f} | {x['submaps']} | {_f(x['placed_fraction'])} | "
                 f"{_f(x['ate_m'])} | {_f(x['gps_average_baseline'])} |")
    L += ["", "| figure | measured | baseline / target |", "|---|---|---|",
          f"| ATE after 20 min of robot time (m) | {_f(at)} | <= {TARGET_ATE_M} (paper, vs "
          f"aerial imagery): {'met' if ok else '**not met**'} |",
          f"| ATE at the end state (m) | {_f(r['ate_m'])} | GPS-average bound "
          f"{_f(r['gps_average_baseline'])} (same data) |",
          f"| ATE without loop closures (m, same run) | "
          f"{_f(r.get('ate_without_loop_closures_m'))} | |",
          f"| ATE after rigid alignment (m) | {_f(r.get('ate_aligned_m'), 3)} | |",
          f"| submaps / constraints / lockdowns | {r.get('submaps')} / {r.get('constraints')}"
          f" / {r.get('lockdowns')} | |",
          f"| every agent holds every item / end state after the robots (robot s) | "
          f"{r.get('all_agents_complete')} / {_f(r.get('converged_after_robots_s'), 0)} | |",
          "| robots done with their readings at (clock s) | " + ", ".join(
              _f(v, 0) for v in (r.get("sensors_finished_at_s") or {}).values())
          + " | = the routes' ends when the machine keeps up |",
          "", f"Plot: `{shown_path(r['plot'], ROOT)}` (blue: ATE; grey: the GPS-average bound; "
          "red: the "
          f"{TARGET_ATE_M} m target and 20 minutes; light grid every 0.5 m and 5 minutes)."]
    return "\n".join(L)
