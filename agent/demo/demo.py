"""The demo fleet: separate agent processes on loopback Zenoh, a shared simulated clock, a report.

``run_demo(DemoOptions(...))`` writes the host configs of a simulated fleet into a fresh run
directory (unique fleet name, free loopback ports, multicast scouting off, so parallel runs never
cross-talk), starts one ``magicmap agent`` process per host, prints a progress line while the
robots map, waits until every agent holds the same items and agrees with the master, reads each
agent's end state over Zenoh (``digest`` and ``graph`` queryables; the map from the GCS), stops
the agents (each writes its summary: traffic, cycle times, trajectory) and writes ``map.png``,
``report.md`` and ``report.json`` (see :mod:`agent.demo.report`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from agent.demo import report as rep
from agent.demo.launcher import Fleet, fleet_configs, free_ports, write_configs
from agent.demo.observer import FleetObserver
from agent.eval.fleet import holdings_converged, max_disagreement
from gcs_master.lockdown import LOCKDOWN_ROTATION_DEG, LOCKDOWN_TRANSLATION_M

#: default real-time factors: the small fleet has 3 front-ends on 2 cores, phase2 has 7
DEFAULT_SCALE = {"small": 3.0, "phase2": 1.0}
POLL_S = 2.0
#: robot seconds after the last robot finished at which the largest pose disagreement is
#: measured, apart from the stopping rule (which ends the demo once it is under the lockdown
#: threshold, so the disagreement at the stop is that rule's, not a measurement)
DISAGREEMENT_AFTER_S = 30.0
"""Wall seconds between the demo's looks at the fleet."""
STARTUP_S = 6.0
"""Wall seconds from launch to simulated time 0: every process imports, opens its store and
its Zenoh session and has met its peers before the first reading is due."""


@dataclass
class DemoOptions:
    scenario: str = "small"
    duration_s: float | None = None
    """Robot seconds to simulate; None = the scenario's full routes."""
    scale: float | None = None
    """Simulated seconds per wall second; None = the scenario's default."""
    faults: Path | None = None
    seed: int = 0
    runs_dir: Path = Path("runs")
    run_dir: Path | None = None
    budget_bps: float = 60_000.0
    settle_s: float = 210.0
    disagreement_after_s: float | None = DISAGREEMENT_AFTER_S
    """Robot seconds after the last robot finished at which the disagreement is measured apart
    from the stopping rule; None = not measured (the fleet stops at its end state, so nothing
    but mapping is in the traffic figures: the short CI fleet)."""
    """Most clock seconds to wait, after the robots have processed their last readings, for
    every agent to hold every item."""
    wall_limit_s: float = 600.0
    lockdown_translation_m: float = LOCKDOWN_TRANSLATION_M
    lockdown_rotation_deg: float = LOCKDOWN_ROTATION_DEG
    surveyed_start: bool = False
    """Fix each robot's first submap at its true staging pose with an operator constraint
    (the paper's HMI "ground truth" input; 5 cm, 1 deg): a surveyed start point, an option
    beside the GPS-only headline."""
    web_port: int | None = None
    """Serve the operator's console from the GCS on this loopback port (``--web``)."""
    hold_s: float = 0.0
    """Wall seconds to keep the fleet (and the console) up after the end state (``--hold``)."""
    ros2: dict[str, Any] | None = None
    """The GCS's ``[ros2]`` section (``magicmap demo --ros2``): it publishes the map and the
    fleet as ROS 2 topics while the demo runs; None = no ROS side."""
    insecure: bool = False
    """Run without identities (nothing signed or checked, plain Zenoh): only to measure what
    security costs (``magicmap bench security``)."""
    progress: Callable[[str], None] | None = None
    write_outputs: bool = True
    snapshot_every_s: float | None = None
    """Read the master's whole graph every this many clock seconds while the fleet runs (the
    map as it stood then: ``result["snapshots"]``, for ATE over time); None = never."""
    cycle: dict[str, Any] = field(default_factory=dict)
    resync: dict[str, Any] = field(default_factory=lambda: {"period_s": 15.0, "timeout_s": 15.0})
    """Resync every 15 robot seconds with 15 s reply timeouts: replies wait for their origin's
    budget (behind its own grid backlog) and the demo's 2 shared cores answer slowly, and a
    fetch that times out waits for a later full round; rounds much more often than this fetch
    grids that are only waiting in their origin's send queue, paying for them twice."""


@dataclass
class FleetState:
    """What the demo last saw of the fleet over Zenoh."""

    t: float
    graphs: dict[str, dict | None]
    hashes: dict[str, str | None]

    def robots_done(self, robots: list[str]) -> bool:
        return all((self.graphs.get(r) or {}).get("sensors_done", False) for r in robots)

    def same_items(self) -> bool:
        hs = list(self.hashes.values())
        return bool(hs) and None not in hs and len(set(hs)) == 1


DEMO_REJOIN_GAP_S = 10.0
"""Clock seconds of silence after which a member heard again counts as back (zenoh.rejoin_gap_s)."""


def store_entries(stores: dict[str, Path]) -> dict[str, dict[str, int]]:
    """``key -> revision`` of the items each (stopped) agent's store holds: the end state read
    from the source of truth itself, after the run."""
    from agent.store import Store
    from agent.transport.resync import is_item

    out = {}
    for aid, path in stores.items():
        with Store(path) as st:
            out[aid] = {k: v for k, v in st.revisions().items() if is_item(k)}
    return out


def link_return_times(faults: Path | None, duration: float) -> list[float]:
    """Clock times at which a fault window (link down, partition) ends within the run."""
    if faults is None:
        return []
    from agent.transport.faults import load_fault_plan

    plan = load_fault_plan(faults)
    ends = [r.end_s for r in (*plan.link_down, *plan.partition) if r.end_s < duration]
    return sorted(set(ends))


def recovery_from_stores(stores: dict[str, Path], returns: list[float],
                         clock) -> list[dict[str, Any]]:
    """Robot seconds after each link return until every agent held every submap that had been
    closed before it, read from the stores after the run (each revision's write time is kept),
    so measuring costs the fleet nothing while it runs."""
    from agent.store import Store
    from protocol import envelope
    from protocol.messages import SubmapGrid

    closed_at: dict[str, dict[tuple[str, int], float]] = {}
    for aid, path in stores.items():
        held: dict[tuple[str, int], float] = {}
        with Store(path) as st:
            for item in st.items():
                if not item.key.endswith("/grid"):
                    continue
                body = envelope.decode(item.payload, key_expr=item.key).body
                if isinstance(body, SubmapGrid) and body.closed:
                    t = (item.stored_at - clock.start_wall) * clock.scale
                    held[(body.robot, body.seq)] = t
        closed_at[aid] = held
    out = []
    for t_up in returns:
        target = {sid for aid, held in closed_at.items() for sid, t in held.items()
                  if sid[0] == aid and t < t_up}
        times = [closed_at[a].get(sid) for a in closed_at for sid in target]
        rec = None if any(t is None for t in times) else max([t_up, *times]) - t_up
        out.append({"link_return_s": t_up, "submaps_to_catch_up": len(target),
                    "recovered_after_s": rec})
    return out


def make_run_dir(runs: Path) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    d = runs / stamp
    k = 1
    while d.exists():
        d = runs / f"{stamp}-{k}"
        k += 1
    d.mkdir(parents=True)
    return d


def observe(obs: FleetObserver, agents: list[str], now: float, full: bool = False
            ) -> FleetState:
    """Counts (or, with ``full``, whole graphs) and compact digests of every agent."""
    graphs = {a: obs.graph(a, timeout_s=3.0, summary=not full) for a in agents}
    hashes = {}
    for a in agents:
        d = obs.digest(a, compact=True, timeout_s=3.0)
        hashes[a] = d.hash if d is not None else None
    return FleetState(now, graphs, hashes)



def _base36(n: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    while True:
        n, r = divmod(n, 36)
        out = digits[r] + out
        if n == 0:
            return out

def with_ros2(cfg, ros2: dict[str, Any]):
    """``cfg`` (the GCS's) with its ROS side on: ``[ros2]`` from ``ros2`` plus ``enabled``."""
    from agent.config import Ros2Config

    return cfg.model_copy(update={"ros2": Ros2Config.model_validate({"enabled": True, **ros2})})


def run_demo(opts: DemoOptions) -> dict[str, Any]:
    """Run the fleet to its end state and return the report (also written to the run dir)."""
    from agent.clock import SimClock
    from agent.sim import load_scenario

    say = opts.progress or (lambda s: print(s, file=sys.stderr, flush=True))
    sc = load_scenario(opts.scenario, seed=opts.seed)
    robots = list(sc.robot_names)
    duration = float(opts.duration_s or sc.duration)
    scale = float(opts.scale or DEFAULT_SCALE.get(opts.scenario, 2.0))
    run_dir = (opts.run_dir or make_run_dir(opts.runs_dir)).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    # unique per run (concurrent demos on one machine stay apart) but short: every key carries
    # it, and a 20-character name cost ~0.15 kbit/s per robot over a deployment's "small"
    fleet_name = "d" + _base36(os.getpid()) + _base36(int(time.time() * 1000) % 36**6)
    ports = free_ports(len(robots) + 1)
    web = None
    if opts.web_port is not None:
        import secrets

        token_file = run_dir / "web.token"
        token_file.write_text(secrets.token_urlsafe(24) + "\n")
        token_file.chmod(0o600)
        web = {"listen": f"127.0.0.1:{int(opts.web_port)}", "token_file": str(token_file)}
    # throwaway identities for this run (secure by default: the demo runs keyed, mTLS, ACL)
    from agent.security.material import new_fleet_material

    material = None if opts.insecure else new_fleet_material(
        run_dir / "keys", fleet_name,
        {"gcs": "master", **{r: "robot" for r in robots}, "ops": "operator"}).root
    start_wall = time.time() + STARTUP_S
    configs = fleet_configs(
        fleet=fleet_name, scenario=opts.scenario, robots=robots, datum=tuple(sc.datum),
        store_dir=run_dir / "store", ports=ports, seed=opts.seed, duration_s=duration,
        clock={"kind": "sim", "start_wall": start_wall, "scale": scale},
        budget_bps=opts.budget_bps,
        faults=opts.faults.resolve() if opts.faults else None, cycle=opts.cycle,
        resync=opts.resync,
        master={"lockdown_translation_m": opts.lockdown_translation_m,
                "lockdown_rotation_deg": opts.lockdown_rotation_deg},
        # the demo's 4 agents catch up at once after a fault window (ZenohOptions.rejoin_gap_s,
        # the default too; set here so the demo's figures do not move with the default)
        rejoin_gap_s=DEMO_REJOIN_GAP_S, material=material, gcs_web=web)
    if opts.ros2 is not None:
        configs[0] = with_ros2(configs[0], opts.ros2)
    paths = write_configs(configs, run_dir / "hosts")
    agents = [c.agent.id for c in configs]
    master = configs[0].agent.id
    clock = SimClock(start_wall, scale)
    say(f"demo: {opts.scenario} fleet {agents} as {len(agents)} processes, fleet "
        f"'{fleet_name}', {duration:.0f} s of robot time at {scale:g}x; run dir {run_dir}")
    wall0 = time.time()
    fleet = Fleet(paths, run_dir / "logs")
    fleet.start()
    if web is not None:
        token = (run_dir / "web.token").read_text().strip()
        say(f"demo: operator's console at http://{web['listen']}/#token={token}")
    endpoints = [c.zenoh.listen[0] for c in configs]
    history: list[dict[str, Any]] = []
    converged_at: float | None = None
    all_done_at: float | None = None
    fixed: dict[str, float] | None = None
    after = opts.disagreement_after_s
    final: FleetState | None = None
    full: dict = {}
    snapshots: list[dict[str, Any]] = []
    next_snapshot = opts.snapshot_every_s
    try:
        from agent.security.runtime import tool_identity

        ops = None if material is None else tool_identity(material, fleet_name, "ops")
        with FleetObserver(fleet_name, endpoints, identity=ops) as obs:
            if opts.surveyed_start:
                publish_surveyed_starts(obs, sc, opts.seed, robots, master)
            done_robots: set[str] = set()
            while True:
                time.sleep(POLL_S)
                now = clock.now()
                dead = [a for a, ok in fleet.alive().items() if not ok]
                if dead:
                    raise RuntimeError(f"agent(s) {dead} exited early; see {run_dir}/logs/")
                if now < 0:
                    continue
                if next_snapshot is not None and now >= next_snapshot:
                    snapshots.append(graph_snapshot(obs.graph(master, timeout_s=10.0), now))
                    next_snapshot = now + float(opts.snapshot_every_s or 0.0)
                # While the robots map, ask only the master (the progress line): query replies
                # are sent traffic too, and the demo must not be what fills the robots' radios.
                ask = [master] if now < duration else \
                    [master, *(r for r in robots if r not in done_robots)]
                graphs = {a: obs.graph(a, timeout_s=3.0, summary=True) for a in ask}
                done_robots |= {r for r in robots if (graphs.get(r) or {}).get("sensors_done")}
                if done_robots == set(robots) and all_done_at is None:
                    all_done_at = now
                hashes: dict[str, str | None] = {}
                if now >= duration and done_robots == set(robots):
                    for a in agents:
                        d = obs.digest(a, compact=True, timeout_s=3.0)
                        hashes[a] = d.hash if d is not None else None
                if fixed is None and all_done_at is not None and after is not None and \
                        now >= all_done_at + after:
                    fixed = _disagreement_now(obs, agents, master, clock, all_done_at)
                state = FleetState(now, graphs, hashes)
                history.append(_snapshot(state, master))
                say(_progress_line(state, master, duration, len(done_robots), len(robots)))
                if hashes and state.same_items():
                    # The end state. The agents keep working (the master's matcher still finds
                    # loop closures and locks what moved), so the digests cannot be read at one
                    # instant: read the master's full digest, then every other agent's, then
                    # the master's again. Converged: each agent held everything the master held
                    # at the first reading, and the master at the last held everything any
                    # other agent did.
                    first = obs.digest(master, timeout_s=5.0)
                    final = observe(obs, agents, clock.now(), full=True)
                    full = {a: obs.digest(a, timeout_s=5.0) for a in agents if a != master}
                    last = obs.digest(master, timeout_s=5.0)
                    full[master] = first
                    dt, _dr = max_disagreement(final.graphs, master)
                    same = holdings_converged(first, [full[a] for a in agents if a != master],
                                              last)
                    if same:
                        full = {a: first for a in agents}
                    if dt <= opts.lockdown_translation_m and same:
                        converged_at = final.t
                        say(f"demo: converged at t={final.t:.1f} s (every agent holds the "
                            f"same items; largest disagreement {dt * 100:.2f} cm)")
                        break
                    say(f"demo: not yet: largest disagreement {dt * 100:.2f} cm, full digests "
                        f"{'equal' if same else 'differ'}")
                if all_done_at is not None and now > max(duration, all_done_at) + opts.settle_s:
                    say("demo: fleet did not converge within the settle time; reporting as is")
                    break
                if time.time() - wall0 > opts.wall_limit_s:
                    say("demo: wall-clock limit reached; reporting as is")
                    break
            if final is None or converged_at is None:
                final = observe(obs, agents, clock.now(), full=True)
            if fixed is None and all_done_at is not None and after is not None:
                at = all_done_at + after  # converged sooner: wait for it
                while clock.now() < at and time.time() - wall0 < opts.wall_limit_s:
                    time.sleep(min(POLL_S, max(0.05, clock.to_wall(at - clock.now()))))
                fixed = _disagreement_now(obs, agents, master, clock, all_done_at)
            raw_map = obs.map(master, {"format": "raw", "channel": "rgb"}, timeout_s=60.0)
        if opts.hold_s > 0:
            say(f"demo: holding the fleet up for {opts.hold_s:g} s")
            hold_until = time.time() + opts.hold_s
            while time.time() < hold_until and all(fleet.alive().values()):
                time.sleep(min(1.0, max(0.0, hold_until - time.time())))
    finally:
        codes = fleet.stop()
    wall_s = time.time() - wall0
    summaries = {}
    for c in configs:
        p = Path(c.store.path).with_suffix(".summary.json")
        summaries[c.agent.id] = json.loads(p.read_text()) if p.exists() else None
    stores = {c.agent.id: Path(c.store.path) for c in configs}
    recovery = recovery_from_stores(stores, link_return_times(opts.faults, duration), clock)
    # what every agent held: at the moment the end state was seen (the fleet keeps running,
    # and a loop closure found while the agents stop may not reach everyone), else at the stop
    held = ({a: dict(d.entries) for a, d in full.items()} if converged_at is not None
            else store_entries(stores))
    result = rep.build_report(
        scenario=sc, seed=opts.seed, robots=robots, master=master, duration=duration,
        scale=scale, wall_s=wall_s, final=final, held=held, summaries=summaries,
        raw_map=raw_map, faults=opts.faults, exit_codes=codes,
        converged_at=converged_at, run_dir=run_dir, recovery=recovery,
        surveyed_start=opts.surveyed_start, robots_done_at=all_done_at,
        disagreement_after_robots=fixed)
    if snapshots:
        snapshots.append(graph_snapshot(final.graphs.get(master), final.t))
        result["snapshots"] = snapshots
    if opts.write_outputs:
        rep.write_outputs(result, run_dir, sc, summaries, final, raw_map, master)
        (run_dir / "progress.json").write_text(json.dumps(history))
    return result


def graph_snapshot(graph: dict | None, t: float) -> dict[str, Any]:
    """``{"t": t, "nodes": [[robot, seq, x, y, theta], ...]}``: the submap poses of a graph
    reply (the master's, read at clock time ``t``)."""
    nodes = [[n["robot"], int(n["seq"]), *(float(v) for v in n["pose"])]
             for n in (graph or {}).get("nodes") or []]
    return {"t": float(t), "nodes": nodes}


def _disagreement_now(obs: FleetObserver, agents: list[str], master: str, clock,
                      robots_done_at: float) -> dict[str, float]:
    """The largest pose disagreement with the master now, and how long after the last robot
    finished (robot seconds) it was measured."""
    import math

    state = observe(obs, agents, clock.now(), full=True)
    dt, dr = max_disagreement(state.graphs, master)
    return {"after_robots_s": state.t - robots_done_at, "max_m": dt,
            "max_deg": math.degrees(dr)}


SURVEY_SIGMA_M = 0.05
SURVEY_SIGMA_DEG = 1.0


def publish_surveyed_starts(obs: FleetObserver, scenario, seed: int, robots: list[str],
                            master: str, timeout_s: float = 15.0) -> None:
    """Publish, as the operator would, each robot's first submap fixed at its true pose at
    time 0 (its staging point; submap 0's origin is the robot's pose when it opened). Waits
    until the master answers, so the fleet is listening; resync delivers it to the rest."""
    from agent.sim import FleetSimulator
    from gcs_master.operator import OPERATOR, fixed_pose_constraint, information
    from protocol import envelope, keys
    from protocol.submap import SubmapId

    truth = FleetSimulator(scenario, seed=seed).ground_truth
    deadline = time.monotonic() + timeout_s
    while obs.digest(master, compact=True, timeout_s=1.0) is None:
        if time.monotonic() > deadline:
            break
        time.sleep(0.3)
    info = information(SURVEY_SIGMA_M, SURVEY_SIGMA_DEG)
    for k, robot in enumerate(robots):
        pose = truth.pose(robot, 0.0)
        body = fixed_pose_constraint(SubmapId(robot, 0), pose, info, time.time(),
                                     cid=f"survey-{robot}")
        sender = obs.signer.agent if obs.signer is not None else OPERATOR
        data = envelope.encode(body, sender=sender, seq=time.time_ns() // 1000 + k,
                               stamp=time.time(), signer=obs.signer)
        obs.put(keys.operator_constraint(obs.fleet, body.id), data)


def _snapshot(state: FleetState, master: str) -> dict[str, Any]:
    g = state.graphs.get(master) or {}
    return {"t": state.t, "hashes": state.hashes,
            "submaps": {a: (x or {}).get("submaps") for a, x in state.graphs.items()},
            "master_submaps": g.get("submaps"), "master_constraints": g.get("constraints")}


def _progress_line(state: FleetState, master: str, duration: float, done: int,
                   robots: int) -> str:
    g = state.graphs.get(master) or {}
    sync = ""
    if state.hashes:
        same = len({h for h in state.hashes.values() if h is not None})
        sync = "  all agents hold the same items" if state.same_items() else \
            f"  {same} different holdings"
    return (f"t={state.t:6.1f}/{duration:.0f} s  submaps={g.get('submaps', '?')} "
            f"constraints={g.get('constraints', '?')} lockdowns={g.get('lockdowns', '?')}  "
            f"robots done {done}/{robots}{sync}")
