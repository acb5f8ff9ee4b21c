"""What a fleet run achieved, from what its agents report: trajectories placed in the
master's frame, their error against ground truth (and the GPS-only baseline), and how far the
agents agree with each other. Pure: dicts and arrays in, figures out (the demo's report reads
them, ``agent/demo/report.py``; definitions in docs/agent.md, "The report").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agent.eval.trajectory import align_se2, fleet_ate
from agent.geometry import compose, wrap_angle


def estimated_trajectories(summaries: dict[str, Any], master_graph: dict | None
                           ) -> dict[str, np.ndarray]:
    """Per robot ``(n, 4)`` of ``stamp, x, y, theta`` in the fleet frame, from its own
    trajectory log and the master's final submap poses (samples in unknown submaps dropped)."""
    if not master_graph:
        return {}
    poses = {(n["robot"], n["seq"]): n["pose"] for n in master_graph["nodes"]}
    out = {}
    for aid, s in summaries.items():
        if not s or not s.get("trajectory"):
            continue
        rows = [r for r in s["trajectory"] if (r[1], r[2]) in poses]
        if not rows:
            continue
        base = np.array([poses[(r[1], r[2])] for r in rows], dtype=np.float64)
        local = np.array([r[3:6] for r in rows], dtype=np.float64)
        glob = compose(base, local)
        out[aid] = np.column_stack([np.array([r[0] for r in rows]), glob])
    return out


def ate(est: dict[str, np.ndarray], ground_truth, align: bool = False
        ) -> tuple[float, dict[str, float]]:
    """Fleet ATE (RMS, m) and each robot's, via ``agent.eval.trajectory.fleet_ate``."""
    if not est:
        return float("nan"), {}
    whole, per = fleet_ate({r: (tr[:, 0], tr[:, 1:4]) for r, tr in est.items()},
                           ground_truth, align=align)
    return whole.rmse, {r: v.rmse for r, v in per.items()}


def gps_average_baseline(fixes: dict, ground_truth, datum, max_hdop: float = 1.5,
                         min_satellites: int = 8) -> dict[str, Any]:
    """What GPS alone can do on this run's own data: a map of perfect shape (the true paths)
    placed by the mean error of every fix that passes the front-end's quality thresholds
    (HDOP, satellites; paper: filtered when HDOP > 1.5 or fewer than 8 satellites). Its ATE is
    the length of that mean error: the GPS bias left after averaging all the fixes there are,
    which no weighting of the same priors can beat on average."""
    errs = []
    per = {}
    for robot, fx in fixes.items():
        good = [f for f in fx if f.fix and f.hdop <= max_hdop and f.satellites >= min_satellites
                and np.isfinite(f.easting) and np.isfinite(f.northing)]
        if not good:
            continue
        st = np.array([f.stamp for f in good])
        meas = np.array([[f.easting - datum[0], f.northing - datum[1]] for f in good])
        e = meas - ground_truth.pose(robot, st)[:, :2]
        errs.append(e)
        per[robot] = {"fixes": len(good), "seconds": float(st.max() - st.min()),
                      "mean_error_m": float(np.hypot(*e.mean(axis=0)))}
    if not errs:
        return {"ate_m": None, "robots": per}
    mean = np.concatenate(errs).mean(axis=0)
    return {"ate_m": float(np.hypot(*mean)), "mean_error": [float(v) for v in mean],
            "robots": per}


def ate_split(est: dict[str, np.ndarray], ground_truth) -> dict[str, Any]:
    """The ATE split into a common offset (the mean position error), the rotation of the best
    rigid fit, and what is left after removing the offset alone (rotation + per-robot error)."""
    if not est:
        return {}
    e = np.concatenate([tr[:, 1:4] for tr in est.values()])
    t = np.concatenate([ground_truth.pose(r, tr[:, 0]) for r, tr in est.items()])
    d = e[:, :2] - t[:, :2]
    off = d.mean(axis=0)
    rigid = align_se2(e, t)
    per = {r: [float(v) for v in (tr[:, 1:3] - ground_truth.pose(r, tr[:, 0])[:, :2]).mean(0)]
           for r, tr in est.items()}
    return {"offset_m": float(np.hypot(*off)), "offset": [float(v) for v in off],
            "after_offset_m": float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1)))),
            "rotation_deg": float(np.rad2deg(wrap_angle(rigid[2]))),
            "heading_error_deg": float(np.rad2deg(np.angle(np.mean(np.exp(
                1j * wrap_angle(e[:, 2] - t[:, 2])))))),
            "mean_error_per_robot": per}


def holdings_converged(first, others: list, last) -> bool:
    """Did every other agent hold everything in the master's ``first`` full digest, and the
    master's ``last`` (read after the others) everything any other agent held (revisions
    included)? ``None`` (no answer) is never converged."""
    if first is None or last is None or any(d is None for d in others):
        return False
    m1, m2 = dict(first.entries or {}), dict(last.entries or {})
    for d in others:
        e = dict(d.entries or {})
        if any(e.get(k, -1) < r for k, r in m1.items()):
            return False
        if any(m2.get(k, -1) < r for k, r in e.items()):
            return False
    return True


def max_disagreement(graphs: dict[str, dict | None], master: str) -> tuple[float, float]:
    """Largest translation (m) and rotation (rad) difference between any agent's submap poses
    and the master's, over the submaps both hold."""
    ref = graphs.get(master)
    if not ref:
        return float("nan"), float("nan")
    mp = {(n["robot"], n["seq"]): n["pose"] for n in ref["nodes"]}
    worst_t, worst_r = 0.0, 0.0
    for aid, g in graphs.items():
        if aid == master or not g:
            continue
        common = [(n["pose"], mp[(n["robot"], n["seq"])]) for n in g["nodes"]
                  if (n["robot"], n["seq"]) in mp]
        if not common:
            continue
        a = np.array([c[0] for c in common])
        b = np.array([c[1] for c in common])
        worst_t = max(worst_t, float(np.max(np.hypot(*(a[:, :2] - b[:, :2]).T))))
        worst_r = max(worst_r, float(np.max(np.abs(wrap_angle(a[:, 2] - b[:, 2])))))
    return worst_t, worst_r
