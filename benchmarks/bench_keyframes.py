"""``magicmap bench keyframes``: the front-end alone on the corrected keyframe logs.

Each corrected log of ``bench realdata`` at each odometry-noise level (seed 0 by default) is
replayed with the ``carmen`` profile and loop closure off (``max_local_tries`` 0), so the map
is the front-end's chain of submaps and nothing else. Between the first scans of consecutive
submaps (about 4 m apart) the chain's relative pose is scored against the corrected poses,
beside the baseline measured on the same pairs in the same run: the noisy odometry that fed it.

Per replay: the heading error per submap step (median and 90th percentile of its size, and its
signed mean: a drift that loop closure has to take out) and the translation error (median,
90th percentile), for the front-end and for its odometry; and scans per CPU second
(docs/replay.md, "magicmap bench keyframes").

    magicmap bench keyframes [--json] [--record] [--only LOG,...] [--seeds N]
                             [--levels moderate,hard] [--scans K] [--jobs J]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from typing import Any

import numpy as np

from agent.geometry import relative, wrap_angle
from agent.io.corrected import read_corrected
from agent.io.odometry_noise import noisy_odometry
from agent.replay.corrected_replay import cut, replay_corrected
from agent.replay.profile import load_profile
from benchmarks.bench_realdata import (
    CORRECTED,
    LEVELS,
    corrected_log_path,
    parse_levels,
    process_pool,
)
from benchmarks.common import machine


def step_errors(truth: np.ndarray, estimate: np.ndarray, pairs: np.ndarray
                ) -> dict[str, float]:
    """Errors of ``estimate``'s relative poses against ``truth``'s over index ``pairs``
    ``(K, 2)``: translation (cm) median / p90, heading (deg) median / p90 of its size, and the
    heading's signed mean (deg per step)."""
    t = relative(truth[pairs[:, 0]], truth[pairs[:, 1]])
    e = relative(estimate[pairs[:, 0]], estimate[pairs[:, 1]])
    trans = 100.0 * np.hypot(e[:, 0] - t[:, 0], e[:, 1] - t[:, 1])
    head = np.degrees(wrap_angle(e[:, 2] - t[:, 2]))
    return {"trans_cm_p50": float(np.median(trans)),
            "trans_cm_p90": float(np.percentile(trans, 90)),
            "head_deg_p50": float(np.median(np.abs(head))),
            "head_deg_p90": float(np.percentile(np.abs(head), 90)),
            "head_deg_mean": float(head.mean())}


def submap_steps(scan_index: np.ndarray, scan_submaps: list) -> np.ndarray:
    """Index pairs (keyframe of submap k's first scan, keyframe of submap k+1's first scan)."""
    firsts, seen = [], set()
    for i, sid in zip(scan_index, scan_submaps, strict=True):
        if sid not in seen:
            seen.add(sid)
            firsts.append(int(i))
    f = np.asarray(firsts, dtype=np.int64)
    return np.stack([f[:-1], f[1:]], axis=-1)


def run_one(log_name: str, level: str, seed: int, scans: int | None) -> dict[str, Any]:
    """One front-end-alone replay and its row."""
    log = cut(read_corrected(corrected_log_path(log_name, "bench keyframes")), scans)
    profile = dataclasses.replace(load_profile("carmen"), max_local_tries=0)
    c0 = time.process_time()
    res = replay_corrected(log, level=level, seed=seed, profile=profile).result
    cpu = time.process_time() - c0
    if res.loop_closures:
        raise RuntimeError(f"bench keyframes: {log_name} closed {res.loop_closures} loops "
                           "with max_local_tries 0")
    index = {float(s): k for k, s in enumerate(log.stamps)}
    scan_index = np.array([index[float(s)] for s in res.stamps])
    estimate = np.zeros_like(log.poses)
    estimate[scan_index] = res.poses
    pairs = submap_steps(scan_index, res.scan_submaps)
    if len(pairs) == 0:
        raise RuntimeError(f"bench keyframes: {log_name} closed fewer than two submaps")
    odometry = noisy_odometry(log.poses, level, seed)
    return {"name": f"{log_name}-corrected", "level": level, "seed": seed,
            "scans": len(res.stamps), "steps": len(pairs),
            "frontend": step_errors(log.poses, estimate, pairs),
            "odometry": step_errors(log.poses, odometry, pairs),
            "scans_per_cpu_s": len(res.stamps) / max(cpu, 1e-9)}


def _job(args: tuple[str, str, int, int | None]) -> dict[str, Any]:
    return run_one(*args)


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="magicmap bench keyframes")
    ap.add_argument("--only", default=None, help="comma-separated corrected logs (default all)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--levels", default=",".join(LEVELS))
    ap.add_argument("--scans", type=int, default=None,
                    help="replay only the first K keyframes of each log")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args(argv)
    logs = a.only.split(",") if a.only else CORRECTED
    levels = parse_levels(a.levels, "bench keyframes")
    for name in logs:
        if name not in CORRECTED:
            raise SystemExit(f"bench keyframes: unknown log {name!r}; have {CORRECTED}")
    todo = [(name, lv, s, a.scans) for name in logs for lv in levels for s in range(a.seeds)]
    with process_pool(min(a.jobs, len(todo))) as pool:
        rows = list(pool.map(_job, todo) if pool is not None else map(_job, todo))
    return {"machine": machine(), "seeds": a.seeds, "levels": levels, "scans": a.scans,
            "rows": rows, "summary": summary(rows)}


def _geomean(values: list[float]) -> float:
    v = [x for x in values if x > 0]
    return float(math.exp(sum(math.log(x) for x in v) / len(v))) if v else math.nan


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Geometric means over the rows, front-end and odometry, and their ratio (computed)."""
    out: dict[str, Any] = {}
    for key in ("head_deg_p50", "head_deg_p90", "trans_cm_p50", "trans_cm_p90"):
        fe = _geomean([r["frontend"][key] for r in rows])
        od = _geomean([r["odometry"][key] for r in rows])
        out[key] = {"frontend": fe, "odometry": od, "ratio": fe / od}
    return out


def markdown(result: dict[str, Any]) -> str:
    rows, s = result["rows"], result["summary"]
    lines = [
        f"Front-end alone (`carmen` profile, loop closure off) on every corrected log, "
        f"levels {', '.join(result['levels'])}, "
        + (f"seeds 0-{result['seeds'] - 1}" if result["seeds"] > 1 else "seed 0")
        + (f", first {result['scans']} keyframes" if result["scans"] else "")
        + ". Errors of each step between the first scans of consecutive submaps against the "
        "corrected poses; the baseline is the noisy odometry over the same steps, same run.",
        "",
        "| log | level | seed | steps | heading deg p50 / p90 (odometry) | heading drift "
        "deg per step (odometry) | translation cm p50 / p90 (odometry) | scans per CPU s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f, o = r["frontend"], r["odometry"]
        lines.append(
            f"| {r['name']} | {r['level']} | {r['seed']} | {r['steps']} | "
            f"{f['head_deg_p50']:.2f} / {f['head_deg_p90']:.2f} ({o['head_deg_p50']:.2f} / "
            f"{o['head_deg_p90']:.2f}) | {f['head_deg_mean']:+.3f} ({o['head_deg_mean']:+.3f}) | "
            f"{f['trans_cm_p50']:.1f} / {f['trans_cm_p90']:.1f} ({o['trans_cm_p50']:.1f} / "
            f"{o['trans_cm_p90']:.1f}) | {r['scans_per_cpu_s']:.0f} |")
    lines += ["", "Geometric means over the rows (front-end / odometry, ratio computed): "
              + "; ".join(f"`{k}` {v['frontend']:.3f} / {v['odometry']:.3f} "
                          f"({v['ratio']:.2f}x)" for k, v in s.items()) + "."]
    return "\n".join(lines)
