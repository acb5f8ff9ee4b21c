"""Optimiser benchmark: our SPA against gtsam's Levenberg-Marquardt, and incremental cycles.

For M3500, Intel and city10000 both solvers start from the file's initial guess with the first
pose held (ours: fixed node; gtsam: a prior with sigma 1e-6, as the issue specifies) and run to
their own convergence test. The cost reported for both is gtsam's ``graph.error(values)`` on the
same factor graph (0.5 * sum r^T Omega r), so the two numbers are computed by one function; ours
is also reported by our own ``PoseGraph.cost()`` as a cross-check of the residual convention.

Incremental: a synthetic fleet graph of the paper's Phase 2 size (446 submaps, 419 GPS priors,
1284 relative constraints), solved once; then each cycle adds one submap with three constraints
(odometry + two matches) and re-optimises warm, as the agent does at 1 Hz. ``incremental_fixed``
repeats this with 90% of the submaps (the oldest) fixed, as after master lockdowns.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.geometry import compose, relative
from agent.io.posegraph_files import read_posegraph
from agent.mapbuilder.optimizer import PoseGraph, SpaOptimizer
from benchmarks.common import hotspot_table, hotspots, machine

DATASETS = {
    "M3500": "posegraph/vertigo/manhattan/originalDataset/g2o/manhattanOlson3500.g2o",
    "intel": "posegraph/se-sync/intel.g2o",
    "city10000": "posegraph/vertigo/city10000/originalDataset/city10000.g2o",
}
TARGET_RATIO = 0.5  # issue 20: our full solve at most half of gtsam LM's wall time
PAPER_INCREMENTAL_MS = 21.0
PAPER_INCREMENTAL_FIXED_MS = 5.0


def _datasets_dir() -> Path:
    import os

    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


def _gtsam_problem(path: Path):
    import gtsam

    graph, initial = gtsam.readG2o(str(path), False)
    first = min(initial.keys())
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-6))
    graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), noise))
    return graph, initial


def _gtsam_solve(graph, initial) -> tuple[Any, int, float]:
    import gtsam

    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    return result, opt.iterations(), time.perf_counter() - t0


def _gtsam_values(g: PoseGraph):
    import gtsam

    values = gtsam.Values()
    for k, p in zip(g.keys(), g.pose_array(), strict=True):
        values.insert(int(k), gtsam.Pose2(*p))
    return values


def bench_dataset(path: Path, repeats: int) -> dict[str, Any]:
    base = read_posegraph(path)
    base.set_fixed(base.keys()[0])
    ours_t, ours_cpu, res, g = [], [], None, None
    graph, initial = _gtsam_problem(path)
    gt_t, gt_cpu, gt_res, gt_it = [], [], None, 0
    for _ in range(repeats):  # interleaved, so load on the shared machine hits both alike
        g = base.copy()
        c0 = time.process_time()
        res = SpaOptimizer().optimize(g)
        ours_cpu.append(time.process_time() - c0)
        ours_t.append(res.seconds)
        c0 = time.process_time()
        gt_res, gt_it, dt = _gtsam_solve(graph, initial)
        gt_cpu.append(time.process_time() - c0)
        gt_t.append(dt)
    ours_s, gtsam_s = statistics.median(ours_t), statistics.median(gt_t)
    profile = None
    if ours_s / gtsam_s > TARGET_RATIO:  # where the time goes, printed beside the miss
        fresh = base.copy()
        profile = hotspots(lambda: SpaOptimizer().optimize(fresh))
    ours_cost = float(graph.error(_gtsam_values(g)))
    gtsam_cost = float(graph.error(gt_res))
    return {
        "ours_s": ours_s, "gtsam_s": gtsam_s, "time_ratio": ours_s / gtsam_s,
        **({"hotspots": profile} if profile is not None else {}),
        "ours_cpu_s": statistics.median(ours_cpu), "gtsam_cpu_s": statistics.median(gt_cpu),
        "ours_cost": ours_cost, "gtsam_cost": gtsam_cost,
        "cost_rel_diff": (ours_cost - gtsam_cost) / gtsam_cost,
        "ours_cost_own": g.cost(), "initial_cost": float(graph.error(initial)),
        "ours_iterations": res.iterations, "ours_solves": res.solves,
        "gtsam_iterations": gt_it, "nodes": len(g), "edges": g.num_edges,
    }


# ----------------------------------------------------------------------------- synthetic fleet
def phase2_graph(
    n_submaps: int = 446, n_priors: int = 419, n_relative: int = 1284, robots: int = 4,
    seed: int = 0,
) -> tuple[PoseGraph, list[tuple]]:
    """A fleet graph of the paper's Phase 2 size, plus the order in which it was built.

    Each robot drives a random walk of submaps 4 m apart; consecutive submaps get odometry
    constraints, submaps of any robot within 12 m get match constraints until ``n_relative``
    relative constraints exist, and ``n_priors`` submaps get GPS priors (2 m sigma, weak
    heading). Initial poses are dead reckoning from noisy odometry, so the graph has work to do.
    Returns the graph and, per submap in insertion order, (key, initial pose, constraints).
    """
    rng = np.random.default_rng(seed)
    per = np.full(robots, n_submaps // robots)
    per[: n_submaps - per.sum()] += 1
    truth, keys = [], []
    for r, count in enumerate(per):
        pose = np.array([30.0 * r, 0.0, rng.uniform(-np.pi, np.pi)])
        for s in range(count):
            if s:
                pose = compose(pose, [4.0, 0.0, rng.normal(0.0, 0.4)])
            truth.append(pose)
            keys.append((f"r{r}", s))
    truth = np.array(truth)
    odo_info = np.diag([25.0, 25.0, 400.0])
    match_info = np.diag([100.0, 100.0, 900.0])

    def noisy(z, info):
        return z + rng.normal(0.0, 1.0, 3) / np.sqrt(np.diag(info))

    steps: dict[int, list] = {k: [] for k in range(len(keys))}
    n_rel = 0
    for k in range(1, len(keys)):
        if keys[k][0] == keys[k - 1][0]:
            z = noisy(relative(truth[k - 1], truth[k]), odo_info)
            steps[k].append(("edge", k - 1, k, z, odo_info))
            n_rel += 1
    dist = np.linalg.norm(truth[:, None, :2] - truth[None, :, :2], axis=-1)
    cand = [(i, j) for i in range(len(keys)) for j in range(i + 2, len(keys)) if dist[i, j] < 12]
    rng.shuffle(cand)
    for i, j in cand[: n_relative - n_rel]:
        z = noisy(relative(truth[i], truth[j]), match_info)
        steps[j].append(("edge", i, j, z, match_info))
    gps_info = np.diag([0.25, 0.25, 1e-2])
    for k in rng.choice(len(keys), n_priors, replace=False):
        z = truth[k] + rng.normal(0.0, 1.0, 3) / np.sqrt(np.diag(gps_info))
        steps[int(k)].append(("prior", int(k), z, gps_info))
    order, poses = [], {}
    for k in range(len(keys)):
        odo = [c for c in steps[k] if c[0] == "edge" and c[1] == k - 1]
        init = compose(poses[k - 1], odo[0][3]) if odo else truth[k] + rng.normal(0, 2, 3)
        poses[k] = init
        order.append((keys[k], init, [
            ("edge", keys[c[1]], keys[c[2]], c[3], c[4]) if c[0] == "edge"
            else ("prior", keys[c[1]], c[2], c[3]) for c in steps[k]
        ]))
    g = PoseGraph()
    for key, init, cons in order:
        _insert(g, key, init, cons)
    return g, order


def _insert(g: PoseGraph, key, init, constraints) -> None:
    g.add_node(key, init)
    for c in constraints:
        if c[0] == "edge":
            g.add_edge(c[1], c[2], c[3], c[4], kind="match")
        else:
            g.add_prior(c[1], c[2], c[3])


def _new_submap(g: PoseGraph, rng: np.random.Generator, step: int) -> None:
    """Add one submap after a random existing one: one odometry and two match constraints."""
    keys = g.keys()
    anchor = keys[int(rng.integers(len(keys)))]
    others = [keys[int(i)] for i in rng.choice(len(keys), 2, replace=False)]
    key = ("new", step)
    z = np.array([4.0, 0.0, 0.1])
    g.add_node(key, compose(g.pose(anchor), z + rng.normal(0, 0.05, 3)))
    g.add_edge(anchor, key, z, np.diag([25.0, 25.0, 400.0]), kind="odometry")
    for o in others:
        zo = relative(g.pose(o), g.pose(key)) + rng.normal(0, 0.05, 3)
        g.add_edge(o, key, zo, np.diag([100.0, 100.0, 900.0]), kind="match")


def bench_incremental(fixed_fraction: float, cycles: int, seed: int = 0) -> dict[str, Any]:
    g, _ = phase2_graph(seed=seed)
    keys = g.keys()
    for k in keys[: int(fixed_fraction * len(keys))]:
        g.set_fixed(k)
    opt = SpaOptimizer()
    opt.optimize(g)
    rng = np.random.default_rng(seed + 1)
    times, cpu, iters = [], [], []
    n0 = len(g)
    for step in range(cycles):
        _new_submap(g, rng, step)
        c0, t0 = time.process_time(), time.perf_counter()
        res = opt.optimize(g)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(res.iterations)
    return {
        "median_ms": 1e3 * statistics.median(times), "cpu_median_ms": 1e3 * statistics.median(cpu),
        "iterations_median": statistics.median(iters), "nodes_start": n0,
        "nodes": len(g), "edges": g.num_edges, "priors": g.num_priors, "free_nodes": res.free_nodes,
    }


def run(argv: list[str]) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="magicmap bench optimizer")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per solver and dataset")
    p.add_argument("--cycles", type=int, default=30, help="incremental cycles to time")
    p.add_argument("--only", nargs="*", default=None, help="subset of dataset names")
    args = p.parse_args(argv)
    root = _datasets_dir()
    out: dict[str, Any] = {"machine": machine(), "datasets": {}}
    for name, rel in DATASETS.items():
        if args.only is not None and name not in args.only:
            continue
        path = root / rel
        if not path.is_file():
            out["datasets"][name] = {"missing": str(path)}
            continue
        out["datasets"][name] = bench_dataset(path, args.repeats)
    out["target_ratio"] = TARGET_RATIO
    inc = bench_incremental(0.0, args.cycles)
    fix = bench_incremental(0.9, args.cycles)
    out["incremental_ms"] = inc["median_ms"]
    out["incremental_fixed_ms"] = fix["median_ms"]
    out["incremental"] = inc
    out["incremental_fixed"] = fix
    out["paper_incremental_ms"] = PAPER_INCREMENTAL_MS
    out["paper_incremental_fixed_ms"] = PAPER_INCREMENTAL_FIXED_MS
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "Full solves from the file's initial guess, first pose held; cost = gtsam "
        "`graph.error` (0.5 sum r^T Omega r) of each solver's result; times are medians.",
        "",
        "| dataset | ours (s) | gtsam LM (s) | ratio | CPU s ours / gtsam | ours cost | gtsam cost "
        "| rel. diff | iterations ours / gtsam |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, d in result["datasets"].items():
        if "missing" in d:
            lines.append(f"| {name} | missing: {d['missing']} | | | | | | | |")
            continue
        lines.append(
            f"| {name} | {d['ours_s']:.3f} | {d['gtsam_s']:.3f} | {d['time_ratio']:.2f} | "
            f"{d['ours_cpu_s']:.3f} / {d['gtsam_cpu_s']:.3f} | "
            f"{d['ours_cost']:.6f} | {d['gtsam_cost']:.6f} | {d['cost_rel_diff']:+.2e} | "
            f"{d['ours_iterations']} / {d['gtsam_iterations']} |"
        )
    inc, fix = result["incremental"], result["incremental_fixed"]
    lines += [
        "",
        f"Incremental cycle (Phase 2 size: {inc['nodes_start']} submaps, 1284 relative "
        f"constraints, {inc['priors']} GPS priors at the start; each cycle adds one submap with "
        f"3 constraints and re-optimises warm; {inc['nodes'] - inc['nodes_start']} cycles):",
        "",
        "| case | ours wall (ms, median) | ours CPU (ms, median) | paper (ms) | iterations "
        "(median) | free nodes (last) |",
        "|---|---|---|---|---|---|",
        f"| all free | {inc['median_ms']:.2f} | {inc['cpu_median_ms']:.2f} | "
        f"{result['paper_incremental_ms']:.0f} | {inc['iterations_median']} | "
        f"{inc['free_nodes']} |",
        f"| 90% fixed | {fix['median_ms']:.2f} | {fix['cpu_median_ms']:.2f} | "
        f"< {result['paper_incremental_fixed_ms']:.0f} | {fix['iterations_median']} | "
        f"{fix['free_nodes']} |",
        "",
        "The paper's figures are from its own hardware (2010); ours from the machine above, "
        "which is shared: CPU time is less affected by other load than wall time.",
    ]
    target = result.get("target_ratio", TARGET_RATIO)
    lines += ["", f"Target: ours at most {target:.1f}x gtsam's wall time on each dataset."]
    for name, d in result["datasets"].items():
        if "hotspots" not in d:
            continue
        lines += ["", f"**Missed on {name}: {d['time_ratio']:.2f}x** (CPU "
                  f"{d['ours_cpu_s'] / d['gtsam_cpu_s']:.2f}x, computed).", "",
                  hotspot_table(d["hotspots"], f"one solve of {name}"), "",
                  "Next step: the numeric LDL^T factorisation of each iteration (`qdldl."
                  "update`) and the first, symbolic one (`factorize_spd`) were most of a "
                  "solve when this was written (2026-12-23), and both are set by the fill "
                  "the elimination order leaves: a better "
                  "fill-reducing ordering than the current one is the first step, then a "
                  "supernodal Cholesky (CHOLMOD) where it can be installed (gtsam's solve is a "
                  "multifrontal Cholesky in C++); the assembly is a small share."]
    return "\n".join(lines)
