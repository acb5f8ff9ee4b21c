"""The fault scenarios as functions returning their figures (``benchmarks/bench_faults.py``
runs them at benchmark size; ``tests/netns/`` run CI-sized versions and assert).

Each builds a :class:`~deploy.netns.fleet.NetnsFleet` (one namespace per host), applies its
fault for real (``ip link set down``, SIGKILL, a ``tbf`` cap), waits until every agent holds the
same items, stops the fleet, and measures from the stores and summaries.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from deploy.netns import analysis
from deploy.netns.fleet import FleetOptions, NetnsFleet


def _end_state(f: NetnsFleet, converged: float | None) -> dict[str, Any]:
    codes = f.stop()
    summaries = f.summaries()
    stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    missing = analysis.missing_items(stores)
    dt, dr = analysis.disagreement(summaries, f.master)
    return {"converged_at_s": converged, "exit_codes": codes, "stores": stores,
            "summaries": summaries, "nothing_lost": not any(missing.values()),
            "missing": {a: len(m) for a, m in missing.items()},
            "closed_submaps": len(analysis.closed_grids(stores[f.master])),
            "disagreement_cm": dt * 100.0, "sequence_reuse": len(analysis.sequence_reuse(stores))}


def _public(r: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in r.items() if k not in ("stores", "summaries")}


def dropout(run_dir: Path, opts: FleetOptions, robot: str = "r2",
            down_s: float = 120.0) -> dict[str, Any]:
    """A robot's link down for ``down_s`` robot seconds, then up."""
    with NetnsFleet(opts, run_dir) as f:
        t_down = f.wait_ready()
        out = f.cut_off(robot, t_down + down_s, wall_limit_s=down_s / opts.scale + 120)
        down_wall, up_wall, t_up = out.down_wall, out.up_wall, out.up_clock
        conv = f.wait_converged(settle_s=600.0, wall_limit_s=300)
        r = _end_state(f, conv)
    st = r["stores"]
    lat_all = analysis.spread_latencies(st, opts.scale)
    others = {a: h for a, h in st.items() if a != robot}  # the robots that stayed connected
    r.update({
        "down_s": down_s, "made_while_down": analysis.produced_between(st[robot], robot,
                                                                         down_wall, up_wall),
        "catch_up_s": analysis.catch_up_after(st, up_wall, opts.scale)["after_s"],
        "same_items_after_up_s": None if conv is None else conv - t_up,
        "spread_all": analysis.percentiles(lat_all),
        "spread_others": analysis.percentiles(analysis.spread_latencies(
            {a: {k: v for k, v in h.items() if f"/robots/{robot}/" not in k}
             for a, h in others.items()}, opts.scale)),
    })
    return _public(r)


def gcs_outage(run_dir: Path, opts: FleetOptions, down_s: float = 90.0) -> dict[str, Any]:
    with NetnsFleet(opts, run_dir) as f:
        t_down = f.wait_ready()
        out = f.cut_off(f.master, t_down + down_s, wall_limit_s=down_s / opts.scale + 120)
        down_wall, up_wall, t_up = out.down_wall, out.up_wall, out.up_clock
        conv = f.wait_converged(settle_s=600.0, wall_limit_s=300)
        r = _end_state(f, conv)
        robots = f.robots
    st = r["stores"]
    exchanged = 0
    for a in robots:
        for b in robots:
            if a != b:
                made = {s for s, t in analysis.closed_grids(st[b]).items()
                        if s[0] == b and down_wall <= t < up_wall}
                exchanged += sum(1 for s, t in analysis.closed_grids(st[a]).items()
                                 if s in made and t < up_wall)
    closed, locked = analysis.lockdown_coverage(st["gcs"])
    cycles = {a: len(analysis.cycles_between(r["summaries"][a], t_down, t_up)) for a in robots}
    r.update({"down_s": down_s, "exchanged_among_robots": exchanged,
              "robot_cycles_while_down": cycles, "locked": locked, "closed": closed,
              "master_catch_up_s": analysis.catch_up_after(st, up_wall, opts.scale)["after_s"],
              "same_items_after_up_s": None if conv is None else conv - t_up})
    return _public(r)


def crash(run_dir: Path, opts: FleetOptions, robot: str = "r1",
          after_s: float = 8.0) -> dict[str, Any]:
    from protocol import envelope

    with NetnsFleet(opts, run_dir) as f:
        t0 = f.wait_ready()
        f.wait_until(t0 + after_s)
        f.kill(robot)
        kill_wall = time.time()
        time.sleep(1.0)
        f.restart(robot)
        restart_wall = time.time()
        conv = f.wait_converged(settle_s=600.0, wall_limit_s=300)
        r = _end_state(f, conv)
    own = r["stores"][robot]
    envs = {k: envelope.decode(h.payload, key_expr=k) for k, h in own.items()}
    seqs_before = [envs[k].seq for k, h in own.items()
                   if h.stored_at < kill_wall and envs[k].sender == robot]
    seqs_after = [envs[k].seq for k, h in own.items()
                  if h.stored_at > restart_wall and envs[k].sender == robot]
    grids = analysis.closed_grids(own)
    r.update({"submaps_before": sum(1 for s, t in grids.items() if s[0] == robot and
                                    t < kill_wall),
              "submaps_after": sum(1 for s, t in grids.items() if s[0] == robot and
                                   t > restart_wall),
              "seq_before_max": max(seqs_before, default=None),
              "seq_after_min": min(seqs_after, default=None)})
    return _public(r)


def capped(run_dir: Path, opts: FleetOptions) -> dict[str, Any]:
    """The fleet through one shared link of ``opts.cap_kbit`` (robot time), or uncapped."""
    with NetnsFleet(opts, run_dir) as f:
        f.wait_ready(wall_limit_s=180)
        conv = f.wait_converged(settle_s=900.0, wall_limit_s=600)
        seconds = max(f.now(), 1e-9)
        cap = f.lab.shared_cap_stats() if opts.cap_kbit is not None else None
        r = _end_state(f, conv)
    goodput = analysis.traffic(r["summaries"], seconds)
    by_class: dict[str, float] = {}
    for per in goodput.values():
        for c, v in per.items():
            by_class[c] = by_class.get(c, 0.0) + v
    r.update({"robots": len(goodput) - 1, "seconds": seconds,
              "goodput_kbit_by_class": by_class,
              "goodput_kbit_total": sum(by_class.values()),
              "link_kbit": None if cap is None else 8.0 * cap["bytes"] / 1000.0 / seconds,
              "link_drops": None if cap is None else cap["drops"],
              "spread": analysis.percentiles(analysis.spread_latencies(r["stores"],
                                                                       opts.scale))})
    return _public(r)
