"""Watch a fleet from inside a lab namespace: one JSON line per interval on stdout.

``python -m deploy.netns.probe --fleet F --connect tcp/10.213.7.1:7447 ... --agent gcs ...``

Runs in the lab's observer host (the test process itself stays in the machine's namespace and
cannot reach lab addresses). Each line: wall time and, per agent, its compact digest (hash,
count) and graph counts (submaps, closed submaps, constraints, lockdowns, sensors_done), or null
when it did not answer. Reads nothing and declares nothing the fleet could mistake for a member
(``agent.demo.observer.FleetObserver``). Stops after ``--seconds`` or when stdin closes.
"""

from __future__ import annotations

import argparse
import json
import select
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from agent.demo.observer import FleetObserver


def _agent_state(obs: FleetObserver, agent: str, timeout_s: float) -> dict | None:
    g = obs.graph(agent, timeout_s=timeout_s, summary=True)
    d = obs.digest(agent, compact=True, timeout_s=timeout_s)
    if g is None or d is None:
        return None
    return {"hash": d.hash, "count": d.count, "submaps": g.get("submaps"),
            "closed": g.get("closed_submaps"), "constraints": g.get("constraints"),
            "lockdowns": g.get("lockdowns"), "sensors_done": g.get("sensors_done", False),
            "stamp": g.get("stamp")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.netns.probe")
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--agent", action="append", required=True)
    ap.add_argument("--mode", choices=["peer", "client"], default="peer",
                    help="client: --connect names a Zenoh router")
    ap.add_argument("--interval", type=float, default=1.0)
    ap.add_argument("--timeout", type=float, default=1.5)
    ap.add_argument("--seconds", type=float, default=600.0)
    args = ap.parse_args(argv)
    end = time.monotonic() + min(args.seconds, 3600.0)
    with FleetObserver(args.fleet, args.connect, mode=args.mode) as obs, \
            ThreadPoolExecutor(max_workers=min(8, len(args.agent))) as pool:
        while time.monotonic() < end:
            t0 = time.monotonic()
            states = dict(zip(args.agent, pool.map(
                lambda a: _agent_state(obs, a, args.timeout), args.agent), strict=True))
            print(json.dumps({"wall": time.time(), "agents": states}), flush=True)
            # stdin closed (the test ended): stop
            r, _, _ = select.select([sys.stdin], [], [], max(0.0, args.interval -
                                                            (time.monotonic() - t0)))
            if r and not sys.stdin.readline():
                break
    return 0


if __name__ == "__main__":
    sys.exit(main())
