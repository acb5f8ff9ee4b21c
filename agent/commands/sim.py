"""``magicmap sim``: simulate a scenario's fleet and write a sensor log with ground truth."""

from __future__ import annotations

import argparse
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulate a fleet scenario and write a sensor log")
    p.add_argument("--scenario", default="small",
                   help="small | orsc | phase2 | phase2long | urban500 (default small)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds (default: until every robot finishes its route)")
    p.add_argument("--seed", type=int, default=0, help="random seed (world details and noise)")
    p.add_argument("--robots", default=None, help="comma-separated subset of robots to log")
    p.add_argument("--out", help="output directory for the log (required unless --list)")
    p.add_argument("--list", action="store_true",
                   help="describe every scenario (size, robots, route length) and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.sim import SCENARIOS, FleetSimulator, load_scenario
    from agent.sim.log import write_log

    if args.list:
        for name in SCENARIOS:
            sc = load_scenario(name, seed=args.seed)
            w = sc.world
            print(f"{name:9s} {w.width:.0f} m x {w.height:.0f} m, {len(sc.robots)} robots "
                  f"({', '.join(sc.robot_names)}), routes {sc.duration:.0f} s, "
                  f"{len(w.segments)} wall segments, datum {sc.datum[0]:.0f} E "
                  f"{sc.datum[1]:.0f} N ({sc.utm_zone})\n          {sc.description}")
        return 0
    if not args.out:
        print("magicmap sim: --out DIR is required", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario, seed=args.seed)
        robots = args.robots.split(",") if args.robots else None
        sim = FleetSimulator(scenario, seed=args.seed, robots=robots)
    except ValueError as exc:
        print(f"magicmap sim: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and args.duration <= 0:
        print("magicmap sim: --duration must be positive", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    meta = write_log(sim, args.out, args.duration)
    wall = time.perf_counter() - t0
    total = sum(meta["counts"].values())
    print(f"{scenario.name}: {len(meta['robots'])} robots, {meta['duration']:.1f} s simulated in "
          f"{wall:.1f} s ({meta['duration'] / max(wall, 1e-9):.0f}x real time), "
          f"{total} readings -> {args.out}")
    return 0
