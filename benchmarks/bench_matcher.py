"""``magicmap bench matcher``: throughput, search time and accuracy of the submap matcher.

Submap pairs come from a simulator scenario (``--scenario``, default ``phase2``; the world raster
and every robot's true route from ``agent.sim``), cut into 4 m submaps by ray casting the laser
into the world (``tests.support.synthetic_scans``), plus a corridor world for self-similar
pairs. Every submap sits in a pose graph with odometry constraints between consecutive submaps
and GPS-like priors (1 m, 3 deg), like the agent's; each pair is matched with the graph's prior
and validated against that graph.

Figures, each beside its baseline from the same run:
- ``correlations_per_s``: exhaustive full-window WGSL kernel (lavapipe here) vs the NumPy
  reference, on the pair with the median point count; ``mean_points`` = mean source points.
- ``match_ms``: median time of the branch-and-bound coarse search over the full window (and of
  the whole three-stage match), with its lookups as a fraction of the exhaustive search's.
- ``recall``: pairs overlapping >= half, accepted and within 10 cm and 1 deg of ground truth.
- ``false_accepts``: accepted matches off by > 0.5 m or 5 deg (corridor pairs included).
"""

from __future__ import annotations

import argparse
import os
import time
import zlib
from typing import Any

import numpy as np

from agent.geometry import relative, transform_points, wrap_angle
from agent.mapbuilder.matcher.branch_bound import BranchAndBound
from agent.mapbuilder.matcher.exhaustive import correlate_numpy, gpu_correlator
from agent.mapbuilder.matcher.likelihood import source_points
from agent.mapbuilder.matcher.matcher import SubmapMatcher
from agent.mapbuilder.matcher.options import MatcherOptions
from agent.mapbuilder.matcher.prior import index_graph, relative_pose_prior
from agent.mapbuilder.matcher.validation import MatchValidator, RejectionCounts
from benchmarks.common import hotspot_table, hotspots, machine, median_time
from protocol.submap import UNKNOWN, Submap, SubmapId
from tests.support.synthetic_scans import (
    World,
    build_submap,
    make_corridor_world,
    make_world,
)

PAPER_CORRELATIONS_PER_S = 200_000  # NVIDIA 9600 GT (paper III-D-3)
TARGET_CORRELATIONS_PER_S = 500_000
TARGET_SHADER_OVER_NUMPY = 2.0  # issue 20: the shader at least twice the NumPy path
TARGET_FULL_WINDOW_MS = 5.0  # issue 20: one exhaustive full-window correlation
ODOM_SIGMA = (0.03, 0.03, np.radians(0.3))
GPS_SIGMA = (1.0, 1.0, np.radians(3.0))


def _scene(name: str, seed: int) -> tuple[World, dict[str, np.ndarray], str]:
    """The world raster and each robot's dense true route; synthetic if the scenario is absent."""
    try:
        from agent.sim import load_scenario

        sc = load_scenario(name, seed=seed)
        world = World(grid=np.asarray(sc.world.occupancy) > 0, resolution=sc.world.resolution)
        routes = {r: np.asarray(t.poses) for r, t in sc.trajectories.items()}
        return world, routes, f"agent.sim scenario {name!r}"
    except (ImportError, ValueError, ModuleNotFoundError) as exc:
        world = make_world(seed)
        rng = np.random.default_rng(seed)
        routes = {}
        from tests.support.synthetic_scans import free_start, straight_path
        for k in range(4):
            legs = [straight_path(free_start(world, rng, length_m=12.0), 12.0, 0.1)
                    for _ in range(3)]
            routes[f"r{k + 1}"] = np.concatenate(legs)
        return world, routes, f"synthetic world (scenario {name!r} unavailable: {exc})"


def _cut(route: np.ndarray, length: float, spacing: float, max_submaps: int
         ) -> list[np.ndarray]:
    """Scan poses of consecutive ``length`` m submaps along a dense route."""
    step = np.hypot(*np.diff(route[:, :2], axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(step)])
    out = []
    for k in range(min(int(s[-1] // length), max_submaps)):
        at = np.arange(k * length, (k + 1) * length + 1e-9, spacing)
        idx = np.clip(np.searchsorted(s, at), 0, len(route) - 1)
        poses = route[idx]
        if np.hypot(*(poses[-1, :2] - poses[0, :2])) > 0.5 * length:  # skip standing still
            out.append(poses)
    return out


def _submaps(world: World, routes: dict[str, np.ndarray], prefix: str, max_per_robot: int,
             seed: int) -> tuple[dict[SubmapId, Submap], dict[SubmapId, np.ndarray]]:
    subs, truth = {}, {}
    for r, route in sorted(routes.items()):
        for k, poses in enumerate(_cut(route, 4.0, 0.25, max_per_robot)):
            sid = SubmapId(f"{prefix}{r}", k)
            noise_seed = seed + 7919 * k + zlib.crc32(r.encode()) % 1000
            subs[sid] = build_submap(world, poses, sid, seed=noise_seed,
                                     pose_noise=(0.004, 0.0008))
            truth[sid] = poses[0]
    return subs, truth


def _overlap(target: Submap, source: Submap, z: np.ndarray) -> float:
    """Fraction of the source's occupied cells that land on known target cells at the truth."""
    pts = transform_points(z, source.occupied_points())
    if len(pts) == 0:
        return 0.0
    col = np.floor((pts[:, 0] - target.origin[0]) / target.resolution).astype(int)
    row = np.floor((pts[:, 1] - target.origin[1]) / target.resolution).astype(int)
    h, w = target.shape
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    known = np.zeros(len(pts), dtype=bool)
    known[ok] = target.occupancy[row[ok], col[ok]] != UNKNOWN
    return float(known.mean())


def _graph(subs: dict[SubmapId, Submap], truth: dict[SubmapId, np.ndarray],
           rng: np.random.Generator):
    from agent.mapbuilder.optimizer import PoseGraph, SpaOptimizer

    g = PoseGraph()
    gps_info = np.diag(1.0 / np.square(GPS_SIGMA))
    odo_info = np.diag(1.0 / np.square(ODOM_SIGMA))
    for sid in sorted(subs):
        noisy = truth[sid] + rng.normal(0, GPS_SIGMA)
        g.add_node(sid, noisy)
        g.add_prior(sid, noisy, gps_info, kind="gps")
        prev = SubmapId(sid.robot, sid.seq - 1)
        if prev in subs:
            z = relative(truth[prev], truth[sid]) + rng.normal(0, ODOM_SIGMA)
            g.add_edge(prev, sid, z, odo_info, kind="odometry")
    SpaOptimizer().optimize(g)
    return g


def _pairs(subs, truth, rng, n_high: int, n_low: int):
    keys = sorted(subs)
    high, low = [], []
    for a_i, a in enumerate(keys):
        for b in keys[a_i + 1:]:
            if a.robot == b.robot and abs(a.seq - b.seq) <= 1:
                continue
            if np.hypot(*(truth[a][:2] - truth[b][:2])) > 12.0:
                continue
            z = relative(truth[a], truth[b])
            ov = _overlap(subs[a], subs[b], z)
            if ov >= 0.5:
                high.append((a, b, ov))
            elif ov >= 0.2:
                low.append((a, b, ov))
    pick = lambda lst, n: [lst[i] for i in sorted(rng.permutation(len(lst))[:n])]  # noqa: E731
    return pick(high, n_high), pick(low, n_low)


def _evaluate(pairs, subs, truth, graph, matcher, validator, counts, label):
    rows = []
    index = index_graph(graph)
    for a, b, ov in pairs:
        prior = relative_pose_prior(graph, a, b, index=index)
        r = matcher.match(subs[b], subs[a], prior)
        accepted, reason = False, r.reason
        if r.proposed:
            v = validator.validate(graph, a, b, r.pose, r.information)
            accepted, reason = v.accepted, v.reason
        counts.add(reason)
        gt = relative(truth[a], truth[b])
        err = r.pose - gt
        rows.append({"set": label, "target": str(a), "source": str(b), "overlap": ov,
                     "accepted": accepted, "reason": reason.split(" ")[0],
                     "err_m": float(np.hypot(err[0], err[1])),
                     "err_deg": float(abs(np.degrees(wrap_angle(err[2])))),
                     "score": r.score, "eigen_ratio": r.eigen_ratio, "points": r.points,
                     "runner_up_nats": r.runner_up_nats,
                     "prior": r.prior.source, "match_ms": 1e3 * r.seconds})
    return rows


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="magicmap bench matcher")
    ap.add_argument("--scenario", default="phase2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=30, help="pairs overlapping >= half")
    ap.add_argument("--low-pairs", type=int, default=15, help="pairs overlapping 0.2-0.5")
    ap.add_argument("--submaps-per-robot", type=int, default=14)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()

    world, routes, source = _scene(args.scenario, args.seed)
    subs, truth = _submaps(world, routes, "", args.submaps_per_robot, args.seed)
    graph = _graph(subs, truth, rng)
    high, low = _pairs(subs, truth, rng, args.pairs, args.low_pairs)

    cworld = make_corridor_world()
    c_routes = {"c1": np.stack([np.linspace(6, 60, 400), np.full(400, 3.5), np.zeros(400)], -1),
                "c2": np.stack([np.linspace(64, 10, 400), np.full(400, 3.3),
                                np.full(400, np.pi)], -1)}
    c_subs, c_truth = _submaps(cworld, c_routes, "", 8, args.seed + 1)
    c_graph = _graph(c_subs, c_truth, rng)
    c_high, c_low = _pairs(c_subs, c_truth, rng, 8, 0)

    options = MatcherOptions(method="branch_bound")
    matcher = SubmapMatcher(options)
    validator = MatchValidator()
    counts = RejectionCounts()
    rows = _evaluate(high + low, subs, truth, graph, matcher, validator, counts, "scenario")
    rows += _evaluate(c_high, c_subs, c_truth, c_graph, matcher, validator, counts, "corridor")

    # throughput: the full coarse window on the pair with the median point count
    all_pairs = high + low
    pts_counts = [len(source_points(subs[b], options.occupied_threshold, options.max_points))
                  for _, b, _ in all_pairs]
    a, b, _ = all_pairs[int(np.argsort(pts_counts)[len(pts_counts) // 2])]
    pts = source_points(subs[b], options.occupied_threshold, options.max_points)
    problem = matcher.coarse_problem(pts, subs[a], relative(graph.pose(a), graph.pose(b)))
    # kernel and reference timed alternately, so both see the same load on a shared machine
    gpu = gpu_correlator()
    t_numpy_all, t_gpu_all = [], []
    correlate_numpy(problem)
    if gpu is not None:
        assert np.array_equal(gpu.correlate(problem), correlate_numpy(problem))
    cpu_numpy_all, cpu_gpu_all = [], []  # process CPU time: lavapipe's threads included
    for _ in range(max(args.repeats, 1)):
        t0, c0 = time.perf_counter(), time.process_time()
        correlate_numpy(problem)
        t_numpy_all.append(time.perf_counter() - t0)
        cpu_numpy_all.append(time.process_time() - c0)
        if gpu is not None:
            t0, c0 = time.perf_counter(), time.process_time()
            gpu.correlate(problem)
            t_gpu_all.append(time.perf_counter() - t0)
            cpu_gpu_all.append(time.process_time() - c0)
    t_numpy = float(np.median(t_numpy_all))
    t_gpu = float(np.median(t_gpu_all)) if t_gpu_all else None
    profile_gpu = hotspots(lambda: gpu.correlate(problem)) if gpu is not None else None
    profile_numpy = hotspots(lambda: correlate_numpy(problem))
    bb_times, bb_fraction = [], []
    for a, b, _ in all_pairs[:10]:  # branch and bound on ten pairs, 3 repeats each
        pts = source_points(subs[b], options.occupied_threshold, options.max_points)
        prior = relative_pose_prior(graph, a, b)
        prob = matcher.coarse_problem(pts, subs[a], prior.mean)

        def search(prob=prob, prior=prior):
            return BranchAndBound(prob).search(prior, options.score_temperature)
        bb_times.append(median_time(search, repeats=3))
        bb_fraction.append(search().lookups / (prob.hypotheses * int(prob.offsets[-1])))

    scen = [r for r in rows if r["set"] == "scenario"]
    hi = [r for r in scen if r["overlap"] >= 0.5]
    good = [r for r in hi if r["accepted"] and r["err_m"] <= 0.10 and r["err_deg"] <= 1.0]
    false = [r for r in rows if r["accepted"] and (r["err_m"] > 0.5 or r["err_deg"] > 5.0)]
    return {
        "machine": machine(),
        "device": gpu.ctx.description if gpu is not None else "none (NumPy only)",
        "source": source,
        "submaps": len(subs) + len(c_subs),
        "window": {"half_x_m": options.window.half_x_m, "half_y_m": options.window.half_y_m,
                   "half_theta_deg": options.window.half_theta_deg,
                   "angles": options.window.angles},
        "hypotheses": problem.hypotheses,
        "mean_points": float(np.mean(pts_counts)),
        "throughput_points": len(source_points(subs[all_pairs[0][1]], 160, 20000)) and
        int(problem.n_points),
        "correlations_per_s": problem.hypotheses / t_gpu if t_gpu else None,
        "correlations_per_s_numpy": problem.hypotheses / t_numpy,
        "correlations_per_s_best": problem.hypotheses / min(t_gpu_all) if t_gpu_all else None,
        "correlations_per_s_numpy_best": problem.hypotheses / min(t_numpy_all),
        "paper_correlations_per_s": PAPER_CORRELATIONS_PER_S,
        "target_correlations_per_s": TARGET_CORRELATIONS_PER_S,
        "exhaustive_gpu_ms": 1e3 * t_gpu if t_gpu else None,
        "exhaustive_numpy_ms": 1e3 * t_numpy,
        "profile_gpu": profile_gpu, "profile_numpy": profile_numpy,
        "exhaustive_gpu_cpu_ms": 1e3 * float(np.median(cpu_gpu_all)) if cpu_gpu_all else None,
        "exhaustive_numpy_cpu_ms": 1e3 * float(np.median(cpu_numpy_all)),
        "cores": os.cpu_count(),
        "target_shader_over_numpy": TARGET_SHADER_OVER_NUMPY,
        "target_full_window_ms": TARGET_FULL_WINDOW_MS,
        "match_ms": 1e3 * float(np.median(bb_times)),
        "match_ms_max": 1e3 * float(np.max(bb_times)),
        "full_match_ms": float(np.median([r["match_ms"] for r in rows])),
        "bb_lookup_fraction": float(np.median(bb_fraction)),
        "pairs_high_overlap": len(hi),
        "pairs_low_overlap": len(scen) - len(hi),
        "pairs_corridor": len(rows) - len(scen),
        "recall": len(good) / max(len(hi), 1),
        "accepted": sum(r["accepted"] for r in rows),
        "false_accepts": len(false),
        "false_accepts_corridor": sum(r["set"] == "corridor" for r in false),
        "outcomes": counts.as_dict(),
        "median_err_m_accepted": float(np.median([r["err_m"] for r in rows if r["accepted"]]
                                                 or [np.nan])),
        "median_err_deg_accepted": float(np.median([r["err_deg"] for r in rows if r["accepted"]]
                                                   or [np.nan])),
        "rows": rows,
        "seconds": time.perf_counter() - t_start,
    }


def markdown(result: dict[str, Any]) -> str:
    r = result
    cps = r["correlations_per_s"]
    cps_s = f"{cps:,.0f}" if cps else "n/a (no GPU adapter)"
    lines = [
        f"Pairs from: {r['source']}; {r['submaps']} submaps (4 m, ray cast), device: "
        f"{r['device']}.",
        f"Window +-{r['window']['half_x_m']} m x +-{r['window']['half_y_m']} m at 10 cm, "
        f"+-{r['window']['half_theta_deg']} deg in {r['window']['angles']} steps = "
        f"{r['hypotheses']:,} hypotheses; mean_points {r['mean_points']:.0f} "
        f"(throughput pair: {r['throughput_points']}).",
        "",
        "| figure | measured | baseline (same run) | target |",
        "|---|---|---|---|",
        f"| correlations_per_s, WGSL exhaustive (median; best) | {cps_s}; "
        + (f"{r['correlations_per_s_best']:,.0f}" if r["correlations_per_s_best"] else "n/a")
        + f" | NumPy reference {r['correlations_per_s_numpy']:,.0f}; "
        f"{r['correlations_per_s_numpy_best']:,.0f}; paper (9600 GT) "
        f"{r['paper_correlations_per_s']:,} | >= {r['target_correlations_per_s']:,} |",
        f"| match_ms, branch and bound, full window (median / max) | {r['match_ms']:.1f} / "
        f"{r['match_ms_max']:.1f} | exhaustive GPU "
        + (f"{r['exhaustive_gpu_ms']:.0f}" if r["exhaustive_gpu_ms"] else "n/a")
        + f" ms, NumPy {r['exhaustive_numpy_ms']:.0f} ms; lookups "
        f"{100 * r['bb_lookup_fraction']:.2f}% of exhaustive | <= 100 |",
        f"| whole match (coarse + refine + posterior + survey), median ms | "
        f"{r['full_match_ms']:.1f} | | |",
        f"| recall (overlap >= 0.5, within 10 cm and 1 deg) | {100 * r['recall']:.0f}% of "
        f"{r['pairs_high_overlap']} | | >= 90% |",
        f"| false_accepts (> 0.5 m or 5 deg) | {r['false_accepts']} of {r['accepted']} accepted "
        f"(corridor: {r['false_accepts_corridor']} of {r['pairs_corridor']} pairs) | | 0 |",
        "",
        f"Outcomes by reason: {r['outcomes']}. Median error of accepted matches: "
        f"{100 * r['median_err_m_accepted']:.1f} cm, {r['median_err_deg_accepted']:.2f} deg. "
        f"Low-overlap pairs (0.2-0.5) in the set: {r['pairs_low_overlap']}.",
    ]
    return "\n".join(lines + _misses(r))


def _misses(r: dict[str, Any]) -> list[str]:
    """The shader's targets (issue 20), and where one is missed this run's profiles and the
    next step."""
    gpu_ms, np_ms = r["exhaustive_gpu_ms"], r["exhaustive_numpy_ms"]
    if gpu_ms is None:
        return ["", "No GPU adapter: the shader's targets were not measured."]
    ratio = np_ms / gpu_ms
    lines = ["", f"Shader targets: >= {r['target_shader_over_numpy']:.0f}x the NumPy path "
             f"(measured {ratio:.2f}x, computed from the medians above), full window <= "
             f"{r['target_full_window_ms']:.0f} ms (measured {gpu_ms:.0f} ms)."]
    if ratio >= r["target_shader_over_numpy"] and gpu_ms <= r["target_full_window_ms"]:
        return lines
    lines += ["", f"**Missed on {r['device']}.**", "",
              hotspot_table(r["profile_gpu"], "one WGSL correlation"), "",
              hotspot_table(r["profile_numpy"], "one NumPy correlation"), "",
              f"Why, measured: one correlation costs the process "
              f"{r['exhaustive_gpu_cpu_ms']:.0f} CPU ms through lavapipe (its rasteriser "
              f"threads included) against {r['exhaustive_numpy_cpu_ms']:.0f} CPU ms through "
              f"NumPy (one thread). lavapipe runs the shader on the same {r['cores']} cores, so "
              f"its best wall time is its CPU time over {r['cores']}, "
              f"{r['exhaustive_gpu_cpu_ms'] / r['cores']:.0f} ms, "
              f"{np_ms / max(r['exhaustive_gpu_cpu_ms'] / r['cores'], 1e-9):.2f}x the NumPy "
              "path's wall time at most (computed): "
              + ("below the target whatever the kernel's schedule, on this machine. "
                 if np_ms / max(r['exhaustive_gpu_cpu_ms'] / r['cores'], 1e-9)
                 < r["target_shader_over_numpy"] else "the target is within reach here. ")
              + "Next step: the kernel's figure on a real GPU, from a device run (none was lent "
              "to this task); on a CPU the matcher uses branch and bound (`match_ms` above), "
              "not the exhaustive kernel."]
    return lines
