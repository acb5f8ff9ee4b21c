"""Fault scenarios on real network faults, hostile input and load; figures for docs/BENCHMARKS.md.

``magicmap bench faults [--only dropout,gcs,crash,cap,hostile,load] [--record]``. Needs root
for the namespace scenarios (they are skipped, and say so, without it). Each scenario prints its
figures beside a baseline from the same run:

* dropout (GCS + 3 robots of ``small``, r2's link down 2 min of robot time): catch-up after the
  link returns vs the normal spread time of the robots that stayed connected;
* gcs (GCS + 2 robots, the GCS cut off 90 s): robots' exchange and cycles meanwhile, re-lock;
* crash (r1 SIGKILLed and restarted from its store): items lost, sequence numbers;
* cap (the phase2 fleet, 7 robots + GCS, through one shared 500 kbit/s link): goodput per class
  and time for a closed submap to reach every agent (median, p95) vs the same fleet uncapped;
* hostile (two agents flooded with bad payloads on every key): stores/graphs before vs after;
* load (20 load robots + GCS, 10 min of robot time): memory, cycle rate, completeness.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ALL = ("dropout", "gcs", "crash", "cap", "hostile", "load")


def _args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="magicmap bench faults")
    ap.add_argument("--only", default=",".join(ALL))
    ap.add_argument("--scale", type=float, default=4.0)
    ap.add_argument("--cap-kbit", type=float, default=500.0)
    ap.add_argument("--cap-duration", type=float, default=40.0)
    ap.add_argument("--cap-budget", type=float, default=100_000.0,
                    help="per-agent send budget in the cap scenario (bit/s of robot time)")
    ap.add_argument("--load-robots", type=int, default=20)
    ap.add_argument("--load-duration", type=float, default=600.0)
    ap.add_argument("--load-scale", type=float, default=1.0,
                    help="clock scale of the load fleet: 21 agents on 2 cores keep their cycle "
                         "rate at 1x, not at 1.5x (docs/operations.md)")
    ap.add_argument("--load-budget", type=float, default=20_000.0,
                    help="per-agent send budget of the load fleet (the synthetic routes make "
                         "~15 kbit/s of grids per robot)")
    ap.add_argument("--out", type=Path, default=None, help="keep run folders here")
    return ap.parse_args(argv)


def run(argv: list[str]) -> dict[str, Any]:
    from benchmarks.common import machine
    from deploy.netns import available

    a = _args(argv)
    only = [s for s in a.only.split(",") if s]
    out = a.out or Path(tempfile.mkdtemp(prefix="bench-faults-"))
    ok, why = available()
    res: dict[str, Any] = {"machine": machine(), "netns": ok, "netns_reason": why,
                           "results": {}, "seconds": {}}
    for name in only:
        if name in ("dropout", "gcs", "crash", "cap") and not ok:
            res["results"][name] = {"skipped": why}
            continue
        t0 = time.time()
        print(f"bench faults: {name} ...", file=sys.stderr, flush=True)
        res["results"][name] = globals()[f"_{name}"](a, out / name)
        res["seconds"][name] = time.time() - t0
    return res


def _dropout(a, d: Path) -> dict:
    from deploy.netns import scenarios
    from deploy.netns.fleet import FleetOptions

    opts = FleetOptions(duration_s=150.0, robot_durations={"r1": 40.0, "r3": 40.0},
                        scale=a.scale, budget_bps=10_000.0, cycle={"matcher": False})
    return scenarios.dropout(d, opts, robot="r2", down_s=120.0)


def _gcs(a, d: Path) -> dict:
    from deploy.netns import scenarios
    from deploy.netns.fleet import FleetOptions

    opts = FleetOptions(robots=["r1", "r2"], duration_s=60.0, scale=a.scale,
                        budget_bps=10_000.0, cycle={"matcher": False})
    return scenarios.gcs_outage(d, opts, down_s=90.0)


def _crash(a, d: Path) -> dict:
    from deploy.netns import scenarios
    from deploy.netns.fleet import FleetOptions

    opts = FleetOptions(robots=["r1", "r2"], duration_s=120.0, robot_durations={"r2": 20.0},
                        scale=a.scale, budget_bps=10_000.0, cycle={"matcher": False})
    return scenarios.crash(d, opts, robot="r1", after_s=15.0)


def _cap(a, d: Path) -> dict:
    from deploy.netns import scenarios
    from deploy.netns.fleet import FleetOptions

    out = {}
    agents = 8  # the GCS and phase2's 7 robots
    # capped: each agent's own budget (a.cap_budget), unaware that each of its puts crosses
    # the shared link once per subscriber; shared: each agent's budget is its share of the
    # link (cap / agents), every put charged once per reachable member (budget.shared_link)
    for label, cap, shared in (("capped", a.cap_kbit, False), ("shared", a.cap_kbit, True),
                               ("uncapped", None, False)):
        budget = 1000.0 * a.cap_kbit / agents if shared else a.cap_budget
        opts = FleetOptions(scenario="phase2", duration_s=a.cap_duration, scale=1.0,
                            budget_bps=budget, cap_kbit=cap, startup_s=20.0,
                            cycle={"matcher": False}, shared_link=shared)
        out[label] = scenarios.capped(d / label, opts)
    return out


def _hostile(a, d: Path) -> dict:
    import json
    import subprocess

    from agent.demo.launcher import Fleet, free_ports
    from agent.demo.observer import FleetObserver
    from tests.support.fleet_support import (
        host_config,
        seed_items,
        unique_fleet,
        wait_for,
        write_store,
    )

    fleet = unique_fleet("hb")
    ids, eps = ["gcs", "g2"], [f"tcp/127.0.0.1:{p}" for p in free_ports(2)]
    items = seed_items(fleet, "r1", n=3)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, aid in enumerate(ids):
        write_store(d / f"{aid}.sqlite", items)
        paths.append(host_config(d, fleet, aid, eps[i], eps[:i]))
    procs = Fleet(paths, d / "logs")
    procs.start()
    try:
        with FleetObserver(fleet, eps) as obs:
            before = {x: wait_for(lambda x=x: obs.digest(x, compact=True, timeout_s=3), 60)
                      for x in ids}
            t0 = time.time()
            r = subprocess.run([sys.executable, "-m", "deploy.netns.hostile", "--fleet", fleet,
                                *sum((["--connect", e] for e in eps), []), "--seconds", "10",
                                "--rate", "3000", "--robot", "r1", "--robot", "r2",
                                "--agent", "gcs", "--agent", "g2"], cwd=ROOT,
                               capture_output=True, text=True, timeout=120)
            sent = json.loads(r.stdout.strip().splitlines()[-1])
            attack = time.time() - t0
            time.sleep(2.0)
            alive = all(procs.alive().values())
            after = {x: obs.digest(x, compact=True, timeout_s=5) for x in ids}
            stats = {x: (obs.graph(x, timeout_s=5) or {}).get("stats", {}) for x in ids}
    finally:
        procs.stop()
    lines = {x: sum("rejected" in ln for ln in (d / "logs" / f"{x}.log").read_text(
        errors="replace").splitlines()) for x in ids}
    return {"sent": sent, "attack_s": attack, "alive": alive,
            "unchanged": {x: before[x].hash == after[x].hash for x in ids},
            "items": before["gcs"].count,
            "rejects": {x: stats[x].get("rejects", {}) for x in ids},
            "rx_overflow": {x: stats[x].get("transport", {}).get("rx_overflow") for x in ids},
            "log_lines": lines}


def _load(a, d: Path) -> dict:
    from deploy.netns.load import LoadOptions, run_load

    opts = LoadOptions(robots=a.load_robots, duration_s=a.load_duration, scale=a.load_scale,
                       budget_bps=a.load_budget, settle_s=300.0,
                       wall_limit_s=a.load_duration / a.load_scale + 600)
    return run_load(opts, d)


def _f(v: Any, nd: int = 1) -> str:
    from benchmarks.common import fmt

    return fmt(v, nd)


def _converged(x: dict[str, Any]) -> str:
    """When the fleet's digests became equal, or that they never did before the settle limit."""
    t = x.get("converged_at_s")
    return f"{t:.0f} s" if t is not None else "**not reached** before the settle limit"


def markdown(r: dict[str, Any]) -> str:
    how = ("real network namespaces (veth + bridge, tbf cap)" if r["netns"]
           else "skipped: " + r["netns_reason"])
    L = [f"Machine: {r['machine']}. Namespace scenarios: {how}.", ""]
    R = r["results"]
    L += ["| scenario | figure | measured | baseline (same run) / target |", "|---|---|---|---|"]
    if "dropout" in R and "skipped" not in R["dropout"]:
        x = R["dropout"]
        L += [f"| 1 link down 120 s (r2 of 3 robots + GCS) | every agent holds every earlier "
              f"submap after link up | {_f(x['catch_up_s'])} s robot time | connected robots' "
              f"submaps reach all: median {_f(x['spread_others']['median'])} s, p95 "
              f"{_f(x['spread_others']['p95'])} s |",
              f"| | submaps r2 made while cut off / nothing lost / same items | "
              f"{x['made_while_down']} / {x['nothing_lost']} / +{_f(x['same_items_after_up_s'])}"
              f" s | nothing lost |",
              f"| | pose disagreement with master | {_f(x['disagreement_cm'], 2)} cm | <= 5 cm |"]
    if "gcs" in R and "skipped" not in R["gcs"]:
        x = R["gcs"]
        L += [f"| 2 GCS down 90 s (2 robots) | submaps robots exchanged meanwhile / their "
              f"cycles | {x['exchanged_among_robots']} / {x['robot_cycles_while_down']} | > 0 |",
              f"| | master holds every earlier submap after link up | "
              f"{_f(x['master_catch_up_s'])} s | |",
              f"| | closed submaps locked by master / disagreement | {x['locked']}/{x['closed']}"
              f" / {_f(x['disagreement_cm'], 2)} cm | all / <= 5 cm |"]
    if "crash" in R and "skipped" not in R["crash"]:
        x = R["crash"]
        L += [f"| 3 SIGKILL r1 + restart | items lost / (sender, seq) reused | "
              f"{sum(x['missing'].values())} / {x['sequence_reuse']} | 0 / 0 |",
              f"| | r1 envelope seq before kill (max) -> after restart (min) | "
              f"{x['seq_before_max']} -> {x['seq_after_min']} | increasing |",
              f"| | r1 closed submaps before / after | {x['submaps_before']} / "
              f"{x['submaps_after']} | |"]
    if "cap" in R and "skipped" not in R["cap"]:
        c, u = R["cap"]["capped"], R["cap"]["uncapped"]
        cls = ", ".join(f"{k} {v:.1f}" for k, v in c["goodput_kbit_by_class"].items())
        ucls = ", ".join(f"{k} {v:.1f}" for k, v in u["goodput_kbit_by_class"].items())
        L += [f"| 4 phase2, {c['robots']} robots + GCS, shared 500 kbit/s | goodput per class "
              f"(kbit/s robot time, sum of agents) | {cls} | uncapped: {ucls} |",
              f"| | link carried / drops | {_f(c['link_kbit'])} kbit/s / {c['link_drops']} | "
              f"cap 500 |",
              f"| | closed submap reaches every agent: median / p95 | "
              f"{_f(c['spread']['median'])} / {_f(c['spread']['p95'])} s (n={c['spread']['n']})"
              f" | uncapped {_f(u['spread']['median'])} / {_f(u['spread']['p95'])} s |",
              f"| | nothing lost | {c['nothing_lost']} | uncapped {u['nothing_lost']} |"]
        s = R["cap"].get("shared")
        if s:
            L += [f"| 4b the same, each agent's budget its share of the link (500 / 8 kbit/s, "
                  f"every put charged once per member: `budget.shared_link`) | link carried / "
                  f"drops | {_f(s['link_kbit'])} kbit/s / {s['link_drops']} | cap 500 |",
                  f"| | closed submap reaches every agent: median / p95 | "
                  f"{_f(s['spread']['median'])} / {_f(s['spread']['p95'])} s (n="
                  f"{s['spread']['n']}) | target p95 <= 10 s |",
                  f"| | nothing lost | {s['nothing_lost']} | all |"]
    if "hostile" in R:
        x = R["hostile"]
        L += [f"| hostile publisher, 2 agents | payloads sent ({_f(x['sent']['rate'], 0)}/s, "
              f"{x['sent']['keys']} keys) | {x['sent']['total']} | |",
              f"| | stores unchanged / agents alive | {x['unchanged']} / {x['alive']} | all "
              f"True |",
              f"| | rejects counted (gcs) | {x['rejects']['gcs']} | |",
              f"| | reject log lines | {x['log_lines']} | << payloads |"]
    if "load" in R:
        x = R["load"]
        L += [f"| load: {x['robots']} robots + GCS, {_f(x['robot_seconds'], 0)} s robot time "
              f"at {x['clock_scale']}x | nothing lost / closed submaps | {x['nothing_lost']} / "
              f"{x['closed_submaps']} | all |",
              f"| | every agent's digest equal, robot time | {_converged(x)} | after the "
              f"routes end at {_f(x['robot_seconds'], 0)} s |",
              f"| | ... after the routes ended | {_f(x.get('converged_after_routes_s'), 0)} s "
              f"| |",
              f"| | every agent's store holds every item at its last revision, robot s after "
              f"the fleet's last item was first stored (store stamps) | "
              f"{_f(x.get('delivery_after_end_s'), 1)} s | target <= 30 s |",
              f"| | largest RSS growth after the routes ended | "
              f"{_f(x.get('rss_after_routes_growth_mb'), 0)} MB | flat |",
              f"| | cycles run / expected: min, median | {_f(x['cycle_rate_min'], 2)}, "
              f"{_f(x['cycle_rate_median'], 2)} | 1.0 |",
              f"| | GCS RSS start / max / end | {_f((x['gcs_rss_mb'] or {}).get('start_mb'), 0)}"
              f" / {_f((x['gcs_rss_mb'] or {}).get('max_mb'), 0)} / "
              f"{_f((x['gcs_rss_mb'] or {}).get('end_mb'), 0)} MB | bounded |",
              f"| | robot RSS max / largest growth while running | "
              f"{_f(x['robot_rss_max_mb'], 0)} / "
              f"{_f(x.get('robot_rss_growth_mb', x.get('robot_rss_growth_second_half_mb')), 0)}"
              f" MB | grows with the map only |",
              f"| | wall time | {_f(x['wall_s'], 0)} s | |"]
    L += ["", "Goodput counts each published byte once; in Zenoh's peer mesh a put travels to "
          "every subscriber over its own TCP link, so the shared link carries several times "
          "the goodput (plus framing, resync replies and TCP resends).",
          "", "Run times: " + ", ".join(f"{k} {v:.0f} s" for k, v in r["seconds"].items()) + ".",
          "Robot seconds are simulated (SimClock); the cap is installed as 500 kbit/s x the clock "
          "scale of wall time. See docs/operations.md for how to read these figures."]
    return "\n".join(L)
