"""Simulator speed: the 7-robot ``phase2`` fleet's sensors against real time.

Figures, all measured in the same run on one core:

* ``realtime_factor_7_robots``: simulated seconds per wall second for every sensor of all seven
  robots (laser, odometry, IMU, GPS, compass, profiler, known movers), readings consumed as
  ``(robot, reading)`` objects; baseline: the issue's 50x target. ``..._cpu`` divides by the
  process's CPU time instead (the same figure on a machine shared with others).
* ``scans_per_s``: laser scans produced per wall second in that run.
* ``raycast_scans_per_s`` vs ``naive_scans_per_s``: the vectorised caster alone against a
  per-beam Python reference on a small sample of the same scans (both given the same culled
  segments), so the speed-up of vectorising is measured, not assumed.

The window simulated starts at ``--start`` (default 100 s, when the robots are inside the stable
blocks, the most cluttered part of the run).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from agent.geometry import compose
from agent.sensors import LaserScan
from agent.sim import FleetSimulator, load_scenario
from agent.sim.raycast import cast, cast_naive
from benchmarks.common import machine

TARGET = 50.0


def run(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="magicmap bench sim")
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds")
    p.add_argument("--start", type=float, default=100.0, help="start of the simulated window")
    p.add_argument("--naive-scans", type=int, default=4, help="scans for the per-beam baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3, help="passes; the fastest is reported")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    scenario = load_scenario("phase2", seed=args.seed)
    sim = FleetSimulator(scenario, seed=args.seed)
    setup_s = time.perf_counter() - t0

    # Best of --repeats passes: on a shared machine the fastest pass is the one least disturbed
    # by other processes (every pass simulates the same readings).
    walls, cpus = [], []
    for _ in range(args.repeats):
        scans = 0
        readings = 0
        sample: list[tuple[str, LaserScan]] = []
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for name, reading in sim.run(args.duration, start=args.start):
            readings += 1
            if isinstance(reading, LaserScan):
                scans += 1
                if len(sample) < 400:
                    sample.append((name, reading))
        walls.append(time.perf_counter() - wall0)
        cpus.append(time.process_time() - cpu0)
    wall, cpu = min(walls), min(cpus)

    # Ray casting alone, vectorised, on the sampled scans; then the per-beam reference.
    gt = sim.ground_truth
    poses = np.array([compose(gt.pose(n, s.stamp), np.array(s.sensor_pose)) for n, s in sample])
    owner, seg = sim.index.candidates(poses[:, :2])
    segments = sim.index.segments[seg]
    c0 = time.perf_counter()
    repeats = 3
    for _ in range(repeats):
        cast(poses, sim.pattern, owner, segments)
    cast_s = (time.perf_counter() - c0) / repeats
    k = min(args.naive_scans, len(poses))
    n0 = time.perf_counter()
    for i in range(k):
        cast_naive(poses[i], sim.pattern, segments[owner == i])
    naive_s = time.perf_counter() - n0

    return {
        "scenario": "phase2",
        "robots": len(sim.robots),
        "window_s": [args.start, args.start + args.duration],
        "setup_s": setup_s,
        "wall_s": wall,
        "cpu_s": cpu,
        "readings": readings,
        "scans": scans,
        "realtime_factor_7_robots": args.duration / wall,
        "realtime_factor_7_robots_cpu": args.duration / cpu,
        "target_realtime_factor": TARGET,
        "scans_per_s": scans / wall,
        "raycast_scans_per_s": len(poses) / cast_s,
        "naive_scans_per_s": k / naive_s if k else float("nan"),
        "raycast_speedup_vs_naive": (len(poses) / cast_s) / (k / naive_s) if k else float("nan"),
        "repeats": args.repeats,
        "load_average_1min": os.getloadavg()[0],
        "machine": machine(),
    }


def markdown(r: dict) -> str:
    target = r["target_realtime_factor"]
    ok = "meets" if r["realtime_factor_7_robots"] >= target else "misses"
    rows = [
        ("realtime_factor_7_robots (wall)", f"{r['realtime_factor_7_robots']:.1f}x",
         f"{target:.0f}x target ({ok} it)"),
        ("realtime factor (CPU time)", f"{r['realtime_factor_7_robots_cpu']:.1f}x",
         f"{target:.0f}x target"),
        ("scans_per_s (full simulator)", f"{r['scans_per_s']:.0f}",
         f"{target * 10 * r['robots']:.0f} needed for the target"),
        ("ray casting alone, scans/s", f"{r['raycast_scans_per_s']:.0f}",
         f"per-beam Python reference {r['naive_scans_per_s']:.1f} "
         f"({r['raycast_speedup_vs_naive']:.0f}x slower)"),
    ]
    table = "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)
    return (f"Simulated {r['window_s'][0]:.0f}-{r['window_s'][1]:.0f} s of the "
            f"`{r['scenario']}` fleet ({r['robots']} robots, every sensor, {r['readings']} "
            f"readings, {r['scans']} scans of 541 beams) in {r['wall_s']:.2f} s wall / "
            f"{r['cpu_s']:.2f} s CPU, fastest of {r['repeats']} passes (scenario setup "
            f"{r['setup_s']:.1f} s, not counted; 1-minute load average "
            f"{r['load_average_1min']:.1f} on {os.cpu_count()} cores, so wall time includes "
            f"waiting for a core).\n\n"
            f"| figure | measured | baseline |\n|---|---|---|\n{table}\n")
