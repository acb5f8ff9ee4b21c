"""Load: many simulated robots and the GCS on one machine, with the real runtime minus front-ends.

A robot's front-end (scan matching, EKF, ray casting) runs on that robot's own computer; what a
big fleet loads on *every* agent is the rest: the store, the transport and its budget, resync,
the fleet-wide pose graph and its optimiser cycle, and the master's lockdowns. So a load robot
here is the runtime's own :class:`agent.runtime.agent.Agent` with its sensor loop replaced by a
**synthetic route** (:class:`SyntheticRoute`): every ``submap_period_s`` it opens a submap,
publishes an open revision half-way and the closed one at the end (ray-cast crops of a shared
synthetic world, ``tests.support.synthetic_maps``), an odometry constraint to the next
submap and a GPS prior (true pose plus noise), and its pose once a second - the same message
mix, sizes and rates as a robot of the ``small`` demo, at no front-end cost. The GCS is the
unmodified agent. Everything goes over real loopback Zenoh between separate processes.

``python -m deploy.netns.load agent --config HOST.toml --world-seed 0`` runs one load robot;
:func:`run_load` runs a whole fleet and measures memory, cycle rate and completeness.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.geometry import relative
from protocol.submap import SubmapId

WORLD_M = (160.0, 160.0)


@dataclass
class SyntheticRoute:
    """Front-end events of one robot on a random walk through a synthetic world."""

    robot: str
    world_seed: int = 0
    submap_period_s: float = 10.0
    gps_sigma_m: float = 0.5
    odom_sigma_m: float = 0.05

    def events(self, duration_s: float) -> Iterator[tuple[float, object, tuple]]:
        """``(stamp, event, (sid, local_pose))`` in stamp order for ``duration_s`` seconds."""
        from agent.slam.events import GpsPrior, OdometryConstraint, SubmapClosed, SubmapUpdated
        from tests.support.synthetic_maps import make_world, random_walk_poses, scan_submap

        world = make_world(*WORLD_M, seed=self.world_seed)
        seed = int.from_bytes(hashlib.blake2b(self.robot.encode(), digest_size=4).digest(), "big")
        n = int(duration_s // self.submap_period_s) + 1
        walk = random_walk_poses(world, n + 1, robots=1, seed=seed)
        rng = np.random.default_rng(seed)
        poses = [p for _, p in walk]
        P = self.submap_period_s
        odo_info = np.diag([1 / self.odom_sigma_m**2] * 2 + [1 / 0.01**2])
        # GPS position and a compass heading (0.1 rad), as the front-end's gated priors carry
        gps_info = np.diag([1 / self.gps_sigma_m**2] * 2 + [1 / 0.1**2])
        for k in range(n):
            sid = SubmapId(self.robot, k)
            t_open = k * P
            if t_open > duration_s:
                return
            noisy = poses[k] + np.r_[rng.normal(0, self.gps_sigma_m, 2), rng.normal(0, 0.1)]
            yield t_open, GpsPrior(sid, noisy, gps_info, t_open), (sid, np.zeros(3))
            half = scan_submap(world, poses[k], sid, stamp=t_open + P / 2, step_m=2.0)
            half.closed, half.revision = False, 1
            yield t_open + P / 2, SubmapUpdated(half), (sid, np.array([2.0, 0.0, 0.0]))
            full = scan_submap(world, poses[k], sid, stamp=t_open + P)
            full.revision = 2
            yield t_open + P, SubmapClosed(full), (sid, np.array([4.0, 0.0, 0.0]))
            z = relative(poses[k], poses[k + 1]) + np.r_[rng.normal(0, self.odom_sigma_m, 2),
                                                           rng.normal(0, 0.01)]
            nxt = SubmapId(self.robot, k + 1)
            yield t_open + P, OdometryConstraint(sid, nxt, z, odo_info, t_open + P), (nxt,
                                                                                     np.zeros(3))


def _load_agent_class():
    from agent.runtime.agent import Agent
    from agent.runtime.codec import event_messages

    class LoadAgent(Agent):
        """The runtime's agent with a synthetic route in place of sensors and front-end."""

        world_seed = 0

        async def _sensor_loop(self) -> None:
            duration = float(self.cfg.sensors.duration_s or 60.0)
            route = SyntheticRoute(self.id, self.world_seed)
            start = max(0.0, self.clock.now())
            first = self._own_seq_floor + 1  # a restarted load robot continues its numbering
            next_pose = -np.inf
            for stamp, event, (sid, local) in route.events(duration):
                if stamp < start - 0.05 or sid.seq < first:
                    continue
                await self.clock.sleep_until(stamp)
                if self._stop.is_set():
                    return
                for out in event_messages(self.fleet, self.id, event, self.clock.now(),
                                          self._opened):
                    self._emit(out)
                if stamp >= next_pose:
                    self._publish_pose(sid, local)
                    next_pose = stamp + 1.0
            self.sensors_done = True

    return LoadAgent


def run_load_agent(config: Path, world_seed: int = 0) -> int:
    from agent.config import load_config

    cfg = load_config(config)
    cls = _load_agent_class()
    cls.world_seed = world_seed
    from agent.runtime.agent import run_agent

    return run_agent(cfg, agent_class=cls)


# --- the fleet --------------------------------------------------------------------------------


@dataclass
class LoadOptions:
    robots: int = 20
    duration_s: float = 600.0
    scale: float = 2.0
    budget_bps: float = 20_000.0
    cycle_hz: float = 1.0
    settle_s: float = 120.0
    startup_s: float = 30.0
    """Wall seconds from launch to the clock's zero: 21 agents starting at once on 2 cores take
    ~14 s; one still starting when the routes begin takes the others' CPU."""
    wall_limit_s: float = 1500.0
    zenoh_extra: dict[str, Any] = field(default_factory=dict)
    """More ``[zenoh]`` settings for every agent (e.g. ``rejoin_gap_s``)."""
    sample_s: float = 2.0
    extra: dict[str, Any] = field(default_factory=dict)


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def run_load(opts: LoadOptions, run_dir: Path, progress=None) -> dict[str, Any]:
    """Run ``opts.robots`` load robots + the GCS until every agent holds the same items;
    returns memory, cycle and completeness figures."""
    import uuid

    from agent.clock import SimClock
    from agent.config import dump_config, parse_config
    from agent.demo.launcher import free_ports
    from agent.demo.observer import FleetObserver
    from deploy.netns import analysis
    from deploy.netns.lab import repo_root

    say = progress or (lambda s: None)
    run_dir = Path(run_dir)
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    fleet = "ld" + uuid.uuid4().hex[:10]
    ids = ["gcs", *[f"r{i:02d}" for i in range(1, opts.robots + 1)]]
    ports = free_ports(len(ids))
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    start_wall = time.time() + opts.startup_s
    clock = SimClock(start_wall, opts.scale)
    procs: dict[str, subprocess.Popen] = {}
    stores = {a: run_dir / "store" / f"{a}.sqlite" for a in ids}
    for i, a in enumerate(ids):
        is_gcs = i == 0
        data = {
            "fleet": {"name": fleet},
            "agent": {"id": a, "role": "gcs" if is_gcs else "robot", "master": is_gcs},
            "sensors": ({"source": "none"} if is_gcs else
                        {"source": "sim", "scenario": "small", "robot": "r1",
                         "duration_s": opts.duration_s}),
            # a star of links to the GCS plus a ring among robots: every agent reaches every
            # other in at most two hops, without 200+ TCP links on one machine
            "zenoh": {"mode": "peer", "listen": [eps[i]],
                      "connect": [] if is_gcs else [eps[0], *([eps[i - 1]] if i > 1 else [])],
                      "multicast_scouting": False, **opts.zenoh_extra},
            "budget": {"bps": opts.budget_bps},
            "store": {"path": str(stores[a])},
            "clock": {"kind": "sim", "start_wall": start_wall, "scale": opts.scale},
            "cycle": {"matcher": False, "rate_hz": opts.cycle_hz, **opts.extra},
            "security": {"insecure": True},
        }
        p = run_dir / "hosts" / f"{a}.toml"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(dump_config(parse_config(data, where=a)))
        cmd = ([sys.executable, "-m", "agent.cli", "agent", "--config", str(p)] if is_gcs else
               [sys.executable, "-m", "deploy.netns.load", "agent", "--config", str(p)])
        with open(run_dir / "logs" / f"{a}.log", "ab") as log:
            procs[a] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                        cwd=repo_root(), start_new_session=True,
                                        env={**__import__("os").environ, "PYTHONPATH":
                                             str(repo_root()), "PYTHONUNBUFFERED": "1"})
    rss: dict[str, list[tuple[float, int]]] = {a: [] for a in ids}
    wall0 = time.time()
    converged_at = None
    last_sample = 0.0
    try:
        with FleetObserver(fleet, [eps[0]]) as obs:
            while time.time() - wall0 < opts.wall_limit_s:
                time.sleep(0.5)
                dead = [a for a, p in procs.items() if p.poll() is not None]
                if dead:
                    raise RuntimeError(f"agent(s) {dead[:5]} exited; see {run_dir}/logs")
                now = clock.now()
                if time.time() - last_sample >= opts.sample_s:
                    last_sample = time.time()
                    for a, p in procs.items():
                        kb = _rss_kb(p.pid)
                        if kb is not None:
                            rss[a].append((now, kb))
                if now < opts.duration_s:
                    continue
                # all agents at once: one round takes one reply time, not 21
                with ThreadPoolExecutor(max_workers=8) as pool:
                    ds = list(pool.map(lambda a: obs.digest(a, compact=True, timeout_s=2.0),
                                       ids))
                hashes = {d.hash if d is not None else None for d in ds}
                say(f"t={now:.0f}: {len(hashes)} distinct holdings")
                if len(hashes) == 1 and None not in hashes:
                    converged_at = now
                    break
                if now > opts.duration_s + opts.settle_s:
                    break
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    wall_s = time.time() - wall0
    summaries = {}
    for a in ids:
        sp = stores[a].with_suffix(".summary.json")
        summaries[a] = json.loads(sp.read_text()) if sp.exists() else None
    held = analysis.read_stores(stores)
    missing = analysis.missing_items(held)
    out = summarise(opts, ids, rss, summaries, missing, held, converged_at, wall_s)
    out["delivery_after_end_s"] = analysis.delivery_after_end(held, opts.scale)["after_s"]
    return out


def summarise(opts: LoadOptions, ids: list[str], rss, summaries, missing, held,
              converged_at, wall_s) -> dict[str, Any]:
    from deploy.netns import analysis

    period = 1.0 / opts.cycle_hz
    cyc = {}
    for a in ids:
        cs = [c for c in (summaries.get(a) or {}).get("cycles", []) if 0 <= c["t"] <=
              opts.duration_s]
        opt_s = np.array([c["optimize_s"] for c in cs]) if cs else np.zeros(1)
        # counted from the agent's first cycle: on a busy machine 21 processes come up at
        # different times, and a cycle cannot run before its process does
        first = cs[0]["t"] if cs else 0.0
        all_cs = (summaries.get(a) or {}).get("cycles", [])
        cyc[a] = {"cycles": len(cs), "expected": int((opts.duration_s - first) / period) + 1,
                  "first_cycle_t": all_cs[0]["t"] if all_cs else None,
                  "optimize_p95_s": float(np.percentile(opt_s, 95)),
                  "optimize_max_s": float(opt_s.max()),
                  "nodes_end": cs[-1]["nodes"] if cs else 0}
    mem = {}
    for a in ids:
        s = rss[a]
        if not s:
            continue
        ts = np.array([t for t, _ in s])
        kb = np.array([v for _, v in s])
        # growth while running: from half-way through the routes (imports, lazy loads done)
        # to the end; the first half of the routes would still count the interpreter start
        steady = np.flatnonzero(ts >= 0.5 * opts.duration_s)
        base = kb[steady[0]] if steady.size else kb[0]
        after = np.flatnonzero(ts >= opts.duration_s)  # the routes have ended
        mem[a] = {"start_mb": kb[0] / 1024, "max_mb": kb.max() / 1024, "end_mb": kb[-1] / 1024,
                  "running_growth_mb": (kb[-1] - base) / 1024,
                  "after_routes_growth_mb": (kb[-1] - kb[after[0]]) / 1024 if after.size
                  else None}
    robots = [a for a in ids if a != "gcs"]
    ratio = [cyc[a]["cycles"] / max(cyc[a]["expected"], 1) for a in ids]
    return {
        "robots": opts.robots, "robot_seconds": opts.duration_s, "clock_scale": opts.scale,
        "wall_s": wall_s, "converged_at_s": converged_at,
        "converged_after_routes_s": (None if converged_at is None
                                     else max(0.0, converged_at - opts.duration_s)),
        "items": len(held.get("gcs", {})), "missing": {a: len(m) for a, m in missing.items()},
        # every agent's store holds every item at the end (checked on the files)
        "nothing_lost": not any(missing.values()),
        "same_items_seen_live": converged_at is not None,
        "closed_submaps": len(analysis.closed_grids(held.get("gcs", {}))),
        "cycle_rate_min": float(min(ratio)), "cycle_rate_median": float(np.median(ratio)),
        "cycles": cyc,
        # agents whose first cycle came after the routes began (their start-up overlapped
        # the others' routes: ``startup_s`` was too short for this machine), with that time
        "started_late": {a: c["first_cycle_t"] for a, c in cyc.items()
                         if c["first_cycle_t"] is None or c["first_cycle_t"] > period},
        "gcs_rss_mb": mem.get("gcs"),
        "robot_rss_max_mb": max((mem[a]["max_mb"] for a in robots if a in mem), default=None),
        "robot_rss_growth_mb": max(
            (mem[a]["running_growth_mb"] for a in robots if a in mem), default=None),
        "rss_after_routes_growth_mb": max(
            (m["after_routes_growth_mb"] for m in mem.values()
             if m["after_routes_growth_mb"] is not None), default=None),
        "memory": mem,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.netns.load")
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("agent", help="run one load robot (synthetic route, real runtime)")
    a.add_argument("--config", type=Path, required=True)
    a.add_argument("--world-seed", type=int, default=0)
    f = sub.add_parser("fleet", help="run a load fleet and print its figures")
    f.add_argument("--robots", type=int, default=20)
    f.add_argument("--duration", type=float, default=600.0)
    f.add_argument("--scale", type=float, default=2.0)
    f.add_argument("--out", type=Path, default=Path("runs/load"))
    args = ap.parse_args(argv)
    if args.cmd == "agent":
        return run_load_agent(args.config, args.world_seed)
    r = run_load(LoadOptions(robots=args.robots, duration_s=args.duration, scale=args.scale),
                 args.out, progress=lambda s: print(s, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
