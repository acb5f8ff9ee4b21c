"""``magicmap demo [--scenario small|phase2] [--faults FILE] [--json] [--duration S] [--ros2]``.

Runs a simulated fleet as separate agent processes over loopback Zenoh on a shared simulated
clock, and writes ``runs/<timestamp>/`` with ``map.png``, ``report.md`` and ``report.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the demo fleet (GCS + robots as separate processes) and "
                                    "write a report")
    p.add_argument("--scenario", default="small", choices=["small", "phase2"],
                   help="simulator scenario and its fleet (default: small, 3 robots + GCS)")
    p.add_argument("--faults", type=Path, default=None,
                   help="fault-injection rules (TOML), e.g. deploy/faults/dropout.toml")
    p.add_argument("--duration", type=float, default=None,
                   help="robot seconds to simulate (default: the scenario's full routes)")
    p.add_argument("--scale", type=float, default=None,
                   help="simulated seconds per wall second (default: 3 for small, 1 for phase2)")
    p.add_argument("--settle", type=float, default=210.0,
                   help="most robot seconds to wait after the robots finish for every agent to "
                        "hold every item (default 210)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--surveyed-start", action="store_true",
                   help="fix each robot's first submap at its true staging pose (an operator "
                        "ground-truth constraint, 5 cm / 1 deg): a surveyed start point")
    p.add_argument("--budget", type=float, default=60_000.0,
                   help="send budget per agent, bits per second of robot time (default 60000: "
                        "the paper's 500 kbit/s mapping budget shared by 8 agents)")
    p.add_argument("--runs", type=Path, default=Path("runs"),
                   help="folder for run directories (default: runs/)")
    p.add_argument("--web", type=int, default=None, metavar="PORT",
                   help="serve the operator's console from the GCS on 127.0.0.1:PORT while the "
                        "demo runs (the URL with the operator's token is printed)")
    p.add_argument("--hold", type=float, default=0.0, metavar="S",
                   help="keep the fleet (and the console) up S wall seconds after the end state")
    p.add_argument("--insecure", action="store_true",
                   help="no identities: nothing signed or checked, plain Zenoh (to measure "
                        "what security costs; the demo runs keyed by default)")
    p.add_argument("--json", action="store_true", help="print report.json to stdout at the end")
    p.add_argument("--ros2", action="store_true",
                   help="the GCS publishes the map and fleet as ROS 2 topics (rmw_zenoh keys, "
                        "domain 0) while the demo runs")
    p.add_argument("--ros2-connect", default="tcp/localhost:7447",
                   help="the ROS Zenoh router the GCS connects to (default tcp/localhost:7447)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.demo.demo import DemoOptions, run_demo

    if args.faults is not None and not args.faults.is_file():
        print(f"magicmap demo: fault file {args.faults} not found", file=sys.stderr)
        return 2
    if args.faults is not None:
        from agent.transport.faults import FaultConfigError, load_fault_plan

        try:
            load_fault_plan(args.faults)
        except FaultConfigError as err:
            print(f"magicmap demo: bad fault file\n{err}", file=sys.stderr)
            return 2
    if args.web is not None and not 0 < args.web < 65536:
        print(f"magicmap demo: --web {args.web}: a TCP port is 1-65535", file=sys.stderr)
        return 2
    if not 0 <= args.hold <= 86400:
        print(f"magicmap demo: --hold {args.hold}: 0 to 86400 seconds", file=sys.stderr)
        return 2
    opts = DemoOptions(scenario=args.scenario, duration_s=args.duration, scale=args.scale,
                       faults=args.faults, seed=args.seed, runs_dir=args.runs,
                       budget_bps=args.budget, settle_s=args.settle,
                       surveyed_start=args.surveyed_start, insecure=args.insecure,
                       web_port=args.web, hold_s=args.hold,
                       ros2={"connect": [args.ros2_connect]} if args.ros2 else None)
    report = run_demo(opts)
    if args.json:
        print(json.dumps(report, indent=2, default=str))
    else:
        from agent.demo.report import markdown

        print(markdown(report))
    return 0
