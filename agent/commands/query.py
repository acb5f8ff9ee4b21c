"""``magicmap query map|graph|digest``: read any agent's global map, pose graph or holdings.

    magicmap query map --agent gcs --out map.png --config deploy/small/gcs.toml   # grey
    magicmap query map --agent gcs --channel rgb --out rgb.png --config deploy/small/gcs.toml
    magicmap query map --agent r1 --region 0,0,20,20 --channel r --resolution 0.2 --out r.png
    magicmap query graph --agent gcs --config deploy/small/gcs.toml [--json]
    magicmap query digest --agent r2 --config deploy/small/gcs.toml
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agent.config import ConfigError
from agent.demo.observer import add_connection_args, observer_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("query", help="query an agent's map, pose graph or digest over Zenoh")
    what = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    m = what.add_parser("map", help="the agent's global map as PNG (or raw tiles)")
    m.add_argument("--out", type=Path, required=True, help="file to write (map.png)")
    m.add_argument("--region", help="x0,y0,x1,y1 in metres of the fleet frame (default: all)")
    m.add_argument("--channel", default=None, choices=["grey", "rgb", "r", "g", "b"],
                   help="grey (PNG default: free white, unknown grey, occupied black), rgb "
                        "(raw default: the channels), r (occupancy likelihood), g (navigation "
                        "cost) or b (vertical cost)")
    m.add_argument("--resolution", type=float, help="metres per pixel (multiples of 0.1)")
    m.add_argument("--format", default="png", choices=["png", "raw"])
    g = what.add_parser("graph", help="the agent's pose graph: submap poses and constraints")
    g.add_argument("--json", action="store_true", help="print the whole snapshot as JSON")
    d = what.add_parser("digest", help="what the agent holds (key and revision of each item)")
    d.add_argument("--json", action="store_true")
    for sp in (m, g, d):
        sp.add_argument("--agent", default="gcs", help="which agent to ask (default gcs)")
        sp.add_argument("--timeout", type=float, default=30.0, help="wall seconds to wait")
        add_connection_args(sp)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        obs = observer_from_args(args)
    except (ValueError, ConfigError) as err:
        print(f"magicmap query: {err}", file=sys.stderr)
        return 2
    with obs:
        if args.what == "map":
            params = {"format": args.format}
            if args.channel:
                params["channel"] = args.channel
            if args.region:
                params["region"] = args.region
            if args.resolution:
                params["resolution"] = str(args.resolution)
            data = obs.map(args.agent, params, timeout_s=args.timeout)
            if data is None:
                print(f"magicmap query: no map from agent {args.agent!r} (not reachable, or it "
                      "holds no placed submap yet)", file=sys.stderr)
                return 1
            args.out.write_bytes(data)
            print(f"wrote {args.out} ({len(data)} bytes) from {args.agent}")
            return 0
        if args.what == "graph":
            snap = obs.graph(args.agent, timeout_s=args.timeout)
            if snap is None:
                print(f"magicmap query: agent {args.agent!r} did not answer", file=sys.stderr)
                return 1
            if args.json:
                print(json.dumps(snap, indent=2))
                return 0
            print(f"{snap['agent']}{' (master)' if snap['master'] else ''} at t={snap['stamp']:.1f}"
                  f": {len(snap['nodes'])} submaps placed ({snap['closed_submaps']} closed grids "
                  f"held), {snap['constraints']} constraints {snap['constraint_kinds']}, "
                  f"{snap['lockdowns']} lockdowns, {snap['pending_edges']} edges waiting")
            for n in sorted(snap["nodes"], key=lambda n: (n["robot"], n["seq"])):
                x, y, t = n["pose"]
                flags = ("fixed " if n["fixed"] else "") + ("closed" if n["closed"] else "")
                print(f"  {n['robot']}/{n['seq']:<4d} x={x:9.3f} y={y:9.3f} "
                      f"theta={t:+.4f}  {flags}")
            return 0
        dig = obs.digest(args.agent, timeout_s=args.timeout)
        if dig is None:
            print(f"magicmap query: agent {args.agent!r} did not answer", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(dig.model_dump(mode="json"), indent=2))
        else:
            print(f"{dig.agent}: {dig.count} items, hash {dig.hash}")
            for k, v in sorted((dig.entries or {}).items()):
                print(f"  {k} r{v}")
        return 0
