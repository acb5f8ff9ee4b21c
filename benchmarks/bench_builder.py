"""Builder benchmark: the global map of 1000 typical submaps by the WGSL shader (lavapipe here)
beside the NumPy reference, an incremental rebuild after 10 submaps move, and the memory of an
800 m x 800 m area rendered through the sliding window.

Submaps: the ``phase2`` scenario's world (200 m x 160 m) scanned along its seven robots' true
routes every 4 m (the front-end closes a submap after 4 m) by the builder's synthetic 270-degree
20 m scanner (``tests.support.synthetic_maps``), topped up to 1000 with random-walk
submaps in the same world; a synthetic world when the simulator is not there.

    magicmap bench [--json] [--record] builder [--submaps N] [--repeats R] [--quick]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import tracemalloc
from typing import Any

import numpy as np

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from benchmarks.common import hotspot_table, hotspots
from protocol.submap import Submap, SubmapId
from tests.support.synthetic_maps import (
    World,
    make_world,
    random_walk_poses,
    scan_submap,
)

PAPER_FULL_MS = 120.0  # 1000 typical submaps on an entry-level GPU (paper, III-D-2)
PAPER_PHASE2_MS = 87.0
TARGET_FULL_MS = 120.0  # issue 20: the paper's GPU figure, on 2 cores
TARGET_INCREMENTAL_MS = 10.0  # issue 20
LOOP_SHIFT = np.array([0.3, 0.2, 0.01])  # what a loop closure moves the incremental case's submaps


def _phase2_world() -> tuple[World, dict[str, np.ndarray], str] | None:
    try:
        from agent.sim import load_scenario

        sc = load_scenario("phase2", seed=0)
    except Exception:  # noqa: BLE001 - simulator missing or broken: use a synthetic world
        return None
    w = World(occupied=sc.world.occupancy > 0, vertical=sc.world.vertical.astype(np.uint8))
    routes = {}
    for name, tr in sc.trajectories.items():
        p, st = tr.poses, tr.stamps
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
        marks = np.searchsorted(dist, np.arange(0.0, dist[-1], 4.0))
        routes[name] = np.column_stack([p[marks], st[marks]])
    return w, routes, "phase2 scenario world and routes"


def typical_submaps(n: int, seed: int = 0
                    ) -> tuple[dict[SubmapId, Submap], dict[SubmapId, np.ndarray], dict]:
    """``n`` submaps of the phase2 world (or a synthetic one) and their true poses."""
    found = _phase2_world()
    submaps: dict[SubmapId, Submap] = {}
    poses: dict[SubmapId, np.ndarray] = {}
    if found is not None:
        world, routes, source = found
        for name, rows in routes.items():
            for seq, row in enumerate(rows):
                if len(submaps) >= n:
                    break
                sid = SubmapId(name, seq)
                submaps[sid] = scan_submap(world, row[:3], sid, stamp=float(row[3]))
                poses[sid] = row[:3].copy()
    else:
        world, source = make_world(200.0, 160.0, seed=seed), "synthetic 200 m x 160 m world"
    from_routes = len(submaps)
    rest = n - from_routes
    if rest > 0:
        for i, (sid, pose) in enumerate(random_walk_poses(world, rest, 7, seed=seed + 1)):
            sid = SubmapId("x" + sid.robot, sid.seq)
            submaps[sid] = scan_submap(world, pose, sid, stamp=3000.0 + 2.0 * sid.seq + 0.01 * i)
            poses[sid] = pose
    info = {"source": source, "from_routes": from_routes, "synthetic_walks": max(rest, 0),
            "mean_cells": float(np.mean([s.occupancy.size for s in submaps.values()])),
            "known_fraction": float(np.mean([(s.occupancy != 128).mean()
                                             for s in submaps.values()]))}
    return submaps, poses, info


def _timed(fn) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def _timed_cpu(fn) -> tuple[Any, float, float]:
    """Wall and process CPU time (ms). lavapipe's threads run in this process, so the CPU
    time is the work done whatever else loads the shared cores (wall time is not)."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def _big_area(n: int, seed: int) -> dict:
    """Memory of the sliding window over an 800 m x 800 m area."""
    world = make_world(800.0, 800.0, seed=seed + 7, blocks_per_100m2=0.08)
    submaps, poses = {}, {}
    for i, (sid, pose) in enumerate(random_walk_poses(world, n, max(8, n // 12), seed=seed)):
        submaps[sid] = scan_submap(world, pose, sid, stamp=float(i))
        poses[sid] = pose
    del world
    opts = BuilderOptions()
    builder = MapBuilder(opts)
    tracemalloc.start()
    gmap, ms = _timed(lambda: builder.render(submaps, poses))
    _, host_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    store = getattr(builder._store.sink, "nbytes", 0) if builder.backend == "wgpu" else \
        builder._store.sink.r.nbytes + builder._store.sink.b.nbytes  # noqa: SLF001
    full_cells = 8000 * 8000
    return {
        "area_m": [800, 800], "submaps": n, "window_m": [gmap.shape[1] * 0.1, gmap.shape[0] * 0.1],
        "windowed": gmap.windowed, "submaps_in_window": gmap.submaps,
        "render_ms": ms, "host_peak_mb": host_peak / 2**20,
        "gpu_store_mb": store / 2**20,
        "gpu_transient_mb": builder.stats.gpu_bytes / 2**20,
        "peak_mb": (host_peak + store + builder.stats.gpu_bytes) / 2**20,
        "memory_limit_mb": opts.memory_limit_mb,
        "whole_area_would_need_mb": full_cells * 26 / 2**20,
    }


def run(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="magicmap bench builder")
    ap.add_argument("--submaps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--big-submaps", type=int, default=400,
                    help="submaps spread over the 800 m x 800 m area")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.submaps, args.repeats, args.big_submaps = 60, 1, 40

    submaps, poses, info = typical_submaps(args.submaps, args.seed)
    window = (0.0, 0.0, 200.0, 160.0)
    gpu = MapBuilder(BuilderOptions())
    result: dict[str, Any] = {"submaps": len(submaps), "map_m": [200, 160], "resolution": 0.1,
                              "backend": gpu.backend, "input": info}
    if gpu.backend == "wgpu":
        from agent.gpu import get_context

        result["device"] = get_context().description  # type: ignore[union-attr]
    ref_map, cold_ms = _timed(lambda: gpu.render(submaps, poses, window))
    result["cold_ms"] = cold_ms  # pipelines, first upload of every submap, first render
    result["upload_mb"] = gpu._store.bytes_written / 2**20  # noqa: SLF001
    fulls, full_cpu = [], []
    for _ in range(args.repeats):
        gpu.invalidate()
        gmap, ms, cpu = _timed_cpu(lambda: gpu.render(submaps, poses, window))
        fulls.append(ms)
        full_cpu.append(cpu)
    result["full_ms"] = statistics.median(fulls)
    result["full_cpu_ms"] = statistics.median(full_cpu)
    result["full_runs_ms"] = fulls
    result["cells"] = int(gmap.r.size)
    result["tiles_fused"] = gpu.stats.tiles_fused
    result["tiles_blurred"] = gpu.stats.tiles_blurred
    result["entries"] = gpu.stats.entries

    # incremental: 10 consecutive submaps of one robot shift (a loop closure), back and forth
    robot = sorted(submaps)[0].robot
    keys = [k for k in sorted(submaps) if k.robot == robot][20:30]
    incs, fused, inc_cpu = [], [], []
    moved = dict(poses)
    for rep in range(max(args.repeats, 2)):
        sign = 1.0 if rep % 2 == 0 else -1.0
        for k in keys:
            moved[k] = poses[k] + sign * LOOP_SHIFT
        inc_map, ms, cpu = _timed_cpu(lambda: gpu.render(submaps, moved, window))
        incs.append(ms)
        inc_cpu.append(cpu)
        fused.append(gpu.stats.tiles_fused)
    result["incremental_ms"] = statistics.median(incs)
    result["incremental_cpu_ms"] = statistics.median(inc_cpu)
    result["incremental_runs_ms"] = incs
    result["incremental_tiles"] = int(np.median(fused))
    result["moved_submaps"] = len(keys)

    # where the time goes, measured in this run (printed where a target is missed)
    def full_render() -> None:
        gpu.invalidate()
        gpu.render(submaps, poses, window)

    result["profile_full"] = hotspots(full_render)
    flip = {k: poses[k] + LOOP_SHIFT for k in keys}
    gpu.render(submaps, poses, window)
    result["profile_incremental"] = hotspots(lambda: gpu.render(submaps, {**poses, **flip},
                                                                 window))

    # the NumPy reference, same inputs, one full render
    ref = MapBuilder(BuilderOptions(), use_gpu=False)
    ref_map, numpy_ms, numpy_cpu = _timed_cpu(lambda: ref.render(submaps, poses, window))
    result["numpy_ms"] = numpy_ms
    result["numpy_cpu_ms"] = numpy_cpu
    same = {c: float((ref_map.channel(c) == gmap.channel(c)).mean()) for c in "rgb"}
    result["identical_fraction"] = same
    result["known_cells"] = float((gmap.r != 128).mean())
    result["paper_full_ms"] = PAPER_FULL_MS
    result["paper_phase2_ms"] = PAPER_PHASE2_MS
    result["target_full_ms"] = TARGET_FULL_MS
    result["target_incremental_ms"] = TARGET_INCREMENTAL_MS
    result["big"] = _big_area(args.big_submaps, args.seed)
    result["load_avg_1m"] = os.getloadavg()[0]  # the cores are shared: how busy they were
    result["peak_mb"] = result["big"]["peak_mb"]
    return result


def markdown(r: dict) -> str:
    b = r["big"]
    same = r["identical_fraction"]
    inp = r["input"]
    rows = [
        ("`full_ms`: shader, {} busy tiles, median of {}".format(r["tiles_fused"],
                                                              len(r["full_runs_ms"])),
         f"{r['full_ms']:.0f} ms",
         f"NumPy reference `numpy_ms` {r['numpy_ms']:.0f} ms "
         f"({r['numpy_ms'] / r['full_ms']:.1f}x the shader's time)",
         f"target {r['target_full_ms']:.0f} ms on 2 cores (the paper's GPU figure)"),
        (f"`incremental_ms`: {r['moved_submaps']} submaps moved, "
         f"{r['incremental_tiles']} tiles redrawn",
         f"{r['incremental_ms']:.0f} ms", f"full render {r['full_ms']:.0f} ms",
         f"target {r['target_incremental_ms']:.0f} ms"),
        (f"`peak_mb`: 800 m x 800 m area, {b['submaps']} submaps, window "
         f"{b['window_m'][0]:.0f} m x {b['window_m'][1]:.0f} m, "
         f"{b['submaps_in_window']} submaps uploaded",
         f"{b['peak_mb']:.0f} MiB",
         f"computed, not measured: the whole area at once would need "
         f"{b['whole_area_would_need_mb']:.0f} MiB",
         f"limit {b['memory_limit_mb']:.0f} MiB + submap store"),
        (f"cold first render: pipelines, {r['upload_mb']:.0f} MiB of submap cells uploaded",
         f"{r['cold_ms']:.0f} ms", "", ""),
    ]
    table = "| figure | measured | baseline (same run) | target / paper |\n|---|---|---|---|\n"
    table += "".join(f"| {a} | {m} | {base} | {t} |\n" for a, m, base, t in rows)
    full_runs = ", ".join(f"{x:.0f}" for x in r["full_runs_ms"])
    inc_runs = ", ".join(f"{x:.0f}" for x in r["incremental_runs_ms"])
    return f"""
Input: {r['submaps']} submaps ({inp['from_routes']} along the routes of the {inp['source']},
{inp['synthetic_walks']} random-walk ones in the same world), {inp['mean_cells']:.0f} cells each
on average ({100 * inp['known_fraction']:.0f} % seen), into a 200 m x 160 m map at 0.1 m
({r['cells']} cells, {100 * r['known_cells']:.0f} % known). Backend: {r['backend']}
({r.get('device', 'no GPU adapter')}).

{table}
Shader and reference agree on {100 * same['r']:.3f} % (R), {100 * same['g']:.3f} % (G),
{100 * same['b']:.3f} % (B) of the cells. Process CPU time (all threads, lavapipe's included;
independent of the other load): full render {r['full_cpu_ms']:.0f} ms, NumPy reference
{r['numpy_cpu_ms']:.0f} ms, incremental {r['incremental_cpu_ms']:.0f} ms. Full runs:
{full_runs} ms; incremental runs: {inc_runs} ms. The 800 m case's peak is NumPy's
traced peak during the render
({b['host_peak_mb']:.0f} MiB) plus the resident submap store ({b['gpu_store_mb']:.0f} MiB)
and the render's GPU tables and buffers ({b['gpu_transient_mb']:.0f} MiB); that render took
{b['render_ms']:.0f} ms. The 2 CPU cores are shared with other work (1-minute load average
{r['load_avg_1m']:.1f} at the end of the run): read the ratios.
{_misses(r)}"""


def _misses(r: dict) -> str:
    """Each missed target with this run's profile and the next step (the step written from
    the profile of 2026-12-23)."""
    out = []
    if r["full_ms"] > r["target_full_ms"]:
        out += ["", f"**Missed: full render {r['full_ms']:.0f} ms > "
                f"{r['target_full_ms']:.0f} ms.**",
                "", hotspot_table(r["profile_full"], "one full render"), "",
                "Next step: `proxy_func` is wgpu-py's call into the device, where the render "
                "waits for lavapipe to run the fuse shader on the same 2 cores (about half the "
                "render); `tile_lists` builds every busy tile's list of submap entries in "
                "NumPy (about a fifth) and `_pairwise_sums` / `blur_window` are the blur, "
                "done in NumPy on a CPU adapter. Keep the tile lists between renders and "
                "rebuild only those of submaps that moved or changed; the shader's share is "
                "what a real GPU removes (the paper's 120 ms is a GPU's figure; no device was "
                "lent to measure it)."]
    if r["incremental_ms"] > r["target_incremental_ms"]:
        out += ["", f"**Missed: incremental {r['incremental_ms']:.0f} ms > "
                f"{r['target_incremental_ms']:.0f} ms.**", "",
                hotspot_table(r["profile_incremental"],
                              f"one incremental render ({r['moved_submaps']} submaps moved)"),
                "", "Next step: `ndarray.copy` is the render handing out a copy of the whole "
                "map's channels (3.2 M cells each) however few tiles changed; hand out the "
                "redrawn tiles (or a copy-on-write view) instead, then the per-call overhead "
                "of the wgpu calls (`proxy_func`, wgpu-py's struct building) of one render."]
    return "\n".join(out) + ("\n" if out else "")
