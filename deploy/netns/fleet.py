"""A simulated fleet with one network namespace per host: the multi-host fault scenarios.

:class:`NetnsFleet` builds a :class:`~deploy.netns.lab.NetnsLab` with a host per agent (GCS and
robots) plus an observer host, writes one host config per agent (listening on its lab address,
connecting to every other agent: a full mesh, so robots keep talking while the GCS is away), and
starts each ``magicmap agent`` inside its host namespace on a shared simulated clock. A probe
(:mod:`deploy.netns.probe`) in the observer host reports what every agent holds once a wall
second. The scenario code drives faults against simulated time (``link_down``/``link_up`` at
robot seconds, ``kill``/``restart`` of an agent process) and, after :meth:`stop`, reads the
stores and summaries to check and measure the end state (:mod:`deploy.netns.analysis`).

The shared rate cap is given in kbit/s of *robot* time (``cap_kbit``) and installed scaled to
wall time (``cap_kbit * scale``), because the agents' budgets, and the paper's 500 kbit/s, are
per robot second while the kernel's ``tbf`` counts wall seconds.
"""

from __future__ import annotations

import functools
import json
import queue
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.clock import SimClock
from agent.config import dump_config, parse_config
from deploy.netns.lab import NetnsLab, repo_root

PORT = 7447


@dataclass
class FleetOptions:
    scenario: str = "small"
    robots: list[str] | None = None
    """Which of the scenario's robots to run (None: all)."""
    robot_sources: dict[str, str] = field(default_factory=dict)
    """agent id -> scenario robot whose readings it replays (load tests run many agents on a
    few simulated routes); default: the robot of the same name."""
    duration_s: float = 60.0
    robot_durations: dict[str, float] = field(default_factory=dict)
    """Robot seconds of readings per agent when not ``duration_s`` (a short-lived robot costs
    little CPU and still relays and stores everything)."""
    scale: float = 4.0
    seed: int = 0
    budget_bps: float = 40_000.0
    cap_kbit: float | None = None
    """Shared cap for the whole fleet in kbit/s of robot time (None: uncapped)."""
    shared_link: bool = False
    """Each agent's budget is its share of the shared link (``budget.shared_link``)."""
    cycle: dict[str, Any] = field(default_factory=dict)
    master: dict[str, Any] = field(default_factory=dict)
    startup_s: float = 10.0
    """Wall seconds from launch to simulated time 0 (imports, stores, sessions). A robot that
    comes up later skips the readings it missed, as a robot switched on late would."""
    gcs_id: str = "gcs"
    probe_interval_s: float = 1.0


@dataclass
class ProbeState:
    wall: float
    t: float
    agents: dict[str, dict | None]

    def hashes(self) -> dict[str, str | None]:
        return {a: (s or {}).get("hash") for a, s in self.agents.items()}

    def same_items(self) -> bool:
        hs = list(self.hashes().values())
        return bool(hs) and None not in hs and len(set(hs)) == 1 and all(
            (s or {}).get("count", 0) > 0 for s in self.agents.values())

    def robots_done(self, robots: list[str]) -> bool:
        return all((self.agents.get(r) or {}).get("sensors_done", False) for r in robots)


@functools.lru_cache(maxsize=8)
def scenario_facts(name: str, seed: int) -> tuple[tuple[float, float], tuple[str, ...]]:
    """A scenario's datum and robot names (building a scenario takes seconds: once per
    process)."""
    from agent.sim import load_scenario

    sc = load_scenario(name, seed=seed)
    return (float(sc.datum[0]), float(sc.datum[1])), tuple(sc.robot_names)


@dataclass(frozen=True)
class Outage:
    """When a link was down: wall times of going down and up, and the clock time it came up."""

    down_wall: float
    up_wall: float
    up_clock: float


class NetnsFleet:
    """``with NetnsFleet(FleetOptions(...), run_dir) as f: f.run_until(...)``."""

    def __init__(self, opts: FleetOptions, run_dir: Path) -> None:
        self.opts = opts
        self.run_dir = Path(run_dir)
        self.datum, names = scenario_facts(opts.scenario, opts.seed)
        self.robots = list(opts.robots or names)
        for r in self.robots:
            src = opts.robot_sources.get(r, r)
            if src not in names:
                raise ValueError(f"scenario {opts.scenario!r} has no robot {src!r}")
        self.master = opts.gcs_id
        self.agents = [self.master, *self.robots]
        self.fleet = "nf" + uuid.uuid4().hex[:10]
        self.lab = NetnsLab([*self.agents, "obs"], uncapped=("obs",))
        self.clock: SimClock | None = None
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {}
        self.events: list[tuple[float, str, str]] = []  # (robot time, what, agent)
        self._probe: subprocess.Popen | None = None
        self._lines: queue.Queue[ProbeState] = queue.Queue()
        self.history: list[ProbeState] = []
        self.configs: dict[str, Path] = {}

    # --- lifecycle --------------------------------------------------------------------------

    def __enter__(self) -> NetnsFleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def endpoint(self, agent: str) -> str:
        return f"tcp/{self.lab.address(agent)}:{PORT}"

    def store_path(self, agent: str) -> Path:
        return self.run_dir / "store" / f"{agent}.sqlite"

    def _config(self, agent: str, start_wall: float) -> Path:
        o = self.opts
        is_gcs = agent == self.master
        data: dict[str, Any] = {
            "fleet": {"name": self.fleet, "datum": list(self.datum)},
            "agent": {"id": agent, "role": "gcs" if is_gcs else "robot", "master": is_gcs},
            "sensors": ({"source": "none"} if is_gcs else
                        {"source": "sim", "scenario": o.scenario,
                         "robot": o.robot_sources.get(agent, agent), "seed": o.seed,
                         "duration_s": o.robot_durations.get(agent, o.duration_s)}),
            "zenoh": self._zenoh_section(agent),
            "budget": {"bps": o.budget_bps, "shared_link": o.shared_link},
            "store": {"path": str(self.store_path(agent))},
            "clock": {"kind": "sim", "start_wall": start_wall, "scale": o.scale},
            "cycle": o.cycle,
            "master": o.master,
            "security": {"insecure": True},
        }
        cfg = parse_config(data, where=agent)
        p = self.run_dir / "hosts" / f"{agent}.toml"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(dump_config(cfg))
        return p

    def _zenoh_section(self, agent: str) -> dict[str, Any]:
        """The ``[zenoh]`` section of ``agent``'s config: a full peer mesh on the lab."""
        others = [self.endpoint(a) for a in self.agents if a != agent]
        return {"mode": "peer", "listen": [self.endpoint(agent)], "connect": others,
                "multicast_scouting": False, "shared_memory": False}

    def _before_agents(self) -> None:
        """Start what the agents need first (nothing here; routers in a routed fleet)."""

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        self.lab.start()
        try:
            if self.opts.cap_kbit is not None:
                self.lab.set_shared_rate(self.opts.cap_kbit * self.opts.scale)
            self._before_agents()  # before the clock's zero: agents get all of startup_s
            start_wall = time.time() + self.opts.startup_s
            self.clock = SimClock(start_wall, self.opts.scale)
            for a in self.agents:
                self.configs[a] = self._config(a, start_wall)
            for a in self.agents:
                self._start_agent(a)
            self._start_probe()
        except BaseException:
            self.close()
            raise

    def _start_agent(self, agent: str) -> None:
        log = open(self.run_dir / "logs" / f"{agent}.log", "ab")  # noqa: SIM115 - child owns it
        env_cmd = ["env", "PYTHONUNBUFFERED=1", "XDG_RUNTIME_DIR=/tmp/magicmap-xdg",
                   f"PYTHONPATH={repo_root()}"]
        cmd = [*env_cmd, sys.executable, "-m", "agent.cli", "-v", "agent", "--config",
               str(self.configs[agent])]
        self.procs[agent] = self.lab.popen(agent, cmd, stdout=log, stderr=subprocess.STDOUT,
                                           cwd=repo_root())
        log.close()

    def _start_probe(self) -> None:
        cmd = ["env", f"PYTHONPATH={repo_root()}", "XDG_RUNTIME_DIR=/tmp/magicmap-xdg",
               sys.executable, "-m", "deploy.netns.probe", "--fleet", self.fleet,
               "--interval", str(self.opts.probe_interval_s),
               *sum((["--connect", self.endpoint(a)] for a in self.agents), []),
               *sum((["--agent", a] for a in self.agents), [])]
        err = open(self.run_dir / "logs" / "probe.log", "ab")  # noqa: SIM115
        self._probe = self.lab.popen("obs", cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=err, text=True, cwd=repo_root())
        err.close()
        threading.Thread(target=self._read_probe, daemon=True).start()

    def _read_probe(self) -> None:
        assert self._probe is not None and self._probe.stdout is not None
        for line in self._probe.stdout:
            try:
                d = json.loads(line)
            except ValueError:
                continue
            t = (d["wall"] - self.clock.start_wall) * self.clock.scale
            self._lines.put(ProbeState(d["wall"], t, d["agents"]))

    def close(self) -> None:
        if self._probe is not None and self._probe.stdin is not None:
            try:
                self._probe.stdin.close()
            except OSError:
                pass
        self.lab.close()

    # --- time and state ---------------------------------------------------------------------

    def now(self) -> float:
        return self.clock.now()

    def latest(self, wait_s: float = 0.0) -> ProbeState | None:
        """The newest probe state (waiting up to ``wait_s`` wall seconds for a new one)."""
        got = None
        end = time.monotonic() + wait_s
        while True:
            try:
                got = self._lines.get(timeout=max(0.0, end - time.monotonic()))
                self.history.append(got)
                while True:
                    got = self._lines.get_nowait()
                    self.history.append(got)
            except queue.Empty:
                pass
            if got is not None or time.monotonic() >= end:
                return got or (self.history[-1] if self.history else None)

    def wait_until(self, t: float, wall_limit_s: float = 600.0) -> None:
        """Sleep (bounded) until simulated time ``t``, collecting probe states meanwhile."""
        end = time.monotonic() + wall_limit_s
        while self.now() < t and time.monotonic() < end:
            self.latest(wait_s=min(0.2, max(0.0, (t - self.now()) / self.opts.scale)))
            self.check_alive()

    def wait_ready(self, wall_limit_s: float = 60.0) -> float:
        """Wait (bounded) until every agent answers and the fleet holds a submap of every
        robot; returns the robot time then. Agents start at different speeds on a busy
        machine, so scenarios time their faults from here rather than from clock zero."""
        end = time.monotonic() + wall_limit_s
        while time.monotonic() < end:
            st = self.latest(wait_s=1.5)
            self.check_alive()
            if st is None or any(v is None for v in st.agents.values()):
                continue
            if min((v.get("submaps") or 0) for v in st.agents.values()) >= len(self.robots):
                return st.t
        raise TimeoutError(f"fleet not ready after {wall_limit_s} s; see {self.run_dir}/logs")

    def check_alive(self) -> None:
        dead = [a for a, p in self.procs.items() if p.poll() is not None]
        if dead:
            raise RuntimeError(f"agent(s) {dead} exited; see {self.run_dir}/logs/")

    # --- faults -----------------------------------------------------------------------------

    def link_down(self, agent: str) -> None:
        self.lab.link_down(agent)
        self.events.append((self.now(), "link_down", agent))

    def link_up(self, agent: str) -> None:
        self.lab.link_up(agent)
        self.events.append((self.now(), "link_up", agent))

    def cut_off(self, agent: str, until_s: float, wall_limit_s: float) -> Outage:
        """Take ``agent``'s link down now and bring it back at clock time ``until_s``; the
        scenarios and their tests judge what happened by the wall times the link was down."""
        self.link_down(agent)
        down_wall = time.time()
        self.wait_until(until_s, wall_limit_s=wall_limit_s)
        self.link_up(agent)
        return Outage(down_wall=down_wall, up_wall=time.time(), up_clock=self.now())

    def kill(self, agent: str) -> None:
        """SIGKILL the agent process (by its pid): nothing in its memory survives."""
        p = self.procs[agent]
        p.kill()
        p.wait(10)
        self.events.append((self.now(), "kill", agent))

    def restart(self, agent: str) -> None:
        self.restarts[agent] = self.restarts.get(agent, 0) + 1
        self._start_agent(agent)
        self.events.append((self.now(), "restart", agent))

    # --- the end ----------------------------------------------------------------------------

    def wait_converged(self, settle_s: float, wall_limit_s: float = 120.0,
                       need: int = 2) -> float | None:
        """Robot time at which every robot had finished its readings and every agent held the
        same items (``need`` probes in a row), or None when ``settle_s`` robot seconds (counted
        from the later of now and the end of the readings) passed first."""
        end_t = max(self.opts.duration_s, self.now()) + settle_s
        deadline = time.monotonic() + wall_limit_s
        streak, first = 0, None
        while self.now() < end_t and time.monotonic() < deadline:
            st = self.latest(wait_s=1.5)
            self.check_alive()
            if st is None:
                continue
            if st.robots_done(self.robots) and st.same_items():
                streak += 1
                first = first if first is not None else st.t
                if streak >= need:
                    return first
            else:
                streak, first = 0, None
        return None

    def stop(self, timeout_s: float = 20.0) -> dict[str, int | None]:
        """SIGTERM every agent (each writes its summary), SIGKILL what remains at timeout."""
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        end = time.monotonic() + timeout_s
        codes = {}
        for a, p in self.procs.items():
            try:
                codes[a] = p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[a] = p.wait(5)
        return codes

    def summaries(self) -> dict[str, dict | None]:
        out = {}
        for a in self.agents:
            p = self.store_path(a).with_suffix(".summary.json")
            out[a] = json.loads(p.read_text()) if p.exists() else None
        return out
