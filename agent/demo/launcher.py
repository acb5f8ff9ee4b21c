"""Start one agent process per host config, and write the host configs of a fleet.

On a real deployment each host runs ``magicmap agent --config deploy/<host>.toml`` itself (under
systemd, say). On one machine (the demo, tests, trying a fleet out) :class:`Fleet` starts them
all as separate processes that talk only over Zenoh, exactly as they would across hosts, with
their output in one log file each. ``python deploy/launch.py deploy/small/*.toml`` is the
command-line form.

:func:`fleet_configs` writes a fleet's host configs: the GCS (master, no sensors) and one robot
per simulator robot, each listening on its own loopback TCP port and connecting to every agent
before it (a full mesh: a robot keeps talking to the others while the GCS is down), multicast
scouting off and a fleet name of its own, so that runs side by side never cross-talk.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from agent import lifeline
from agent.config import AgentConfig, dump_config, load_config, parse_config


def free_ports(n: int) -> list[int]:
    """``n`` distinct loopback TCP ports that were free a moment ago."""
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def fleet_configs(
    *, fleet: str, scenario: str, robots: list[str], datum: tuple[float, float],
    store_dir: Path, ports: list[int], seed: int = 0, duration_s: float | None = None,
    clock: dict | None = None, budget_bps: float = 10_000.0, faults: Path | None = None,
    cycle: dict | None = None, master: dict | None = None, resync: dict | None = None,
    gcs_id: str = "gcs", gcs_map_rate_hz: float = 0.1, rejoin_gap_s: float | None = None,
    material: Path | None = None, gcs_web: dict | None = None,
) -> list[AgentConfig]:
    """The GCS's and every robot's config for a simulated fleet (GCS first). The GCS rebuilds
    the global map every ``1 / gcs_map_rate_hz`` clock seconds (robots only when asked).
    ``material``: the fleet's identities (``magicmap keys new``); None runs it insecure.
    ``gcs_web``: the GCS's ``[web]`` section (the operator's console), if any."""
    ids = [gcs_id, *robots]
    if len(ports) < len(ids):
        raise ValueError(f"need {len(ids)} ports, got {len(ports)}")
    endpoints = [f"tcp/127.0.0.1:{p}" for p in ports[: len(ids)]]
    out = []
    for i, aid in enumerate(ids):
        is_gcs = i == 0
        data: dict = {
            "fleet": {"name": fleet, "datum": list(datum)},
            "agent": {"id": aid, "role": "gcs" if is_gcs else "robot", "master": is_gcs},
            "sensors": ({"source": "none"} if is_gcs else
                        {"source": "sim", "scenario": scenario, "robot": aid, "seed": seed,
                         **({"duration_s": duration_s} if duration_s else {})}),
            "zenoh": {"mode": "peer", "listen": [endpoints[i]], "connect": endpoints[:i],
                      "multicast_scouting": False,
                      **({"rejoin_gap_s": rejoin_gap_s} if rejoin_gap_s else {})},
            "budget": {"bps": budget_bps},
            # absolute: the configs are written elsewhere and relative paths would be read
            # relative to where they are written
            "store": {"path": str(Path(store_dir).resolve() / f"{aid}.sqlite")},
            "clock": clock or {"kind": "real"},
            "cycle": {**({"map_rate_hz": gcs_map_rate_hz} if is_gcs else {}), **(cycle or {})},
            "master": master or {},
            "security": ({"material": str(Path(material).resolve())} if material is not None
                         else {"insecure": True}),
            "resync": resync or {},
            "faults": {"file": str(faults)} if faults else {},
            "web": (gcs_web or {}) if is_gcs else {},
        }
        out.append(parse_config(data, where=f"<fleet config {aid}>"))
    return out


def write_configs(configs: list[AgentConfig], folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for cfg in configs:
        p = folder / f"{cfg.agent.id}.toml"
        p.write_text(dump_config(cfg))
        paths.append(p)
    return paths


@dataclass
class AgentProcess:
    config: Path
    id: str
    log: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    kind: str = "agent"  # or "router" (``magicmap router``, agent.transport.router)


@dataclass
class Fleet:
    """Agent processes started from host config files; ``stop()`` ends them (SIGTERM first)."""

    configs: list[Path]
    log_dir: Path
    clock_start: float | None = None
    extra_env: dict[str, str] = field(default_factory=dict)
    agents: dict[str, AgentProcess] = field(default_factory=dict)
    _lifeline: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        found = []
        for p in self.configs:
            kind, aid, _ = read_host_config(Path(p))  # fail here, before anything starts
            found.append(AgentProcess(Path(p), aid, self.log_dir / f"{aid}.log", kind=kind))
        # routers first: agents in client mode wait for their router at start
        for a in sorted(found, key=lambda a: a.kind != "router"):
            if a.id in self.agents:
                raise ValueError(f"two configs name {a.id!r}: {self.agents[a.id].config}, "
                                 f"{a.config}")
            self.agents[a.id] = a

    def _command(self, a: AgentProcess) -> list[str]:
        cmd = [sys.executable, "-m", "agent.cli", "-v", a.kind, "--config", str(a.config)]
        if self.clock_start is not None and a.kind == "agent":
            cmd += ["--clock-start", repr(self.clock_start)]
        return cmd

    def start(self, only: str | None = None) -> None:
        """Start the agents (or one). Each holds the read end of this process's lifeline
        (``agent.lifeline``): should this process die without :meth:`stop`, they stop."""
        if self._lifeline is None:
            self._lifeline = lifeline.make()
        read_fd = self._lifeline[0]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.extra_env,
               **lifeline.child_env(read_fd)}
        env.setdefault("XDG_RUNTIME_DIR", "/tmp/magicmap-xdg")
        for a in self.agents.values():
            if only is not None and a.id != only:
                continue
            with open(a.log, "ab") as log:
                a.proc = subprocess.Popen(self._command(a), stdout=log, stderr=subprocess.STDOUT,
                                          env=env, start_new_session=True, pass_fds=(read_fd,))

    def alive(self) -> dict[str, bool]:
        return {aid: a.proc is not None and a.proc.poll() is None for aid, a in self.agents.items()}

    def kill(self, agent_id: str) -> None:
        """SIGKILL one agent (crash tests): nothing it held in memory survives."""
        a = self.agents[agent_id]
        if a.proc is not None and a.proc.poll() is None:
            a.proc.send_signal(signal.SIGKILL)
            a.proc.wait()

    def restart(self, agent_id: str) -> None:
        self.kill(agent_id)
        self.agents[agent_id].restarts += 1
        self.start(only=agent_id)

    def stop(self, timeout_s: float = 20.0) -> dict[str, int | None]:
        """SIGTERM every agent (they write their summaries), SIGKILL what is left at timeout."""
        for a in self.agents.values():
            if a.proc is not None and a.proc.poll() is None:
                a.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for a in self.agents.values():
            if a.proc is None:
                continue
            try:
                a.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                a.proc.send_signal(signal.SIGKILL)
                a.proc.wait()
        if self._lifeline is not None:
            for fd in self._lifeline:
                os.close(fd)
            self._lifeline = None
        return {aid: (a.proc.returncode if a.proc else None) for aid, a in self.agents.items()}

    def __enter__(self) -> Fleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def busy_listeners(configs: list[Path]) -> list[str]:
    """For each config whose listen endpoints another process holds, a line naming the config
    and the holder (pid and its agent config): a second launch says who is in the way."""
    from agent.port_holders import busy_endpoints

    out = []
    for p in configs:
        _, aid, listen = read_host_config(Path(p))
        for ep, holder in busy_endpoints(listen):
            who = holder.describe() if holder else "in use (holder not found)"
            out.append(f"{aid} ({p}): listen {ep}: {who}")
    return out


def read_host_config(path: Path) -> tuple[str, str, list[str]]:
    """``(kind, id, listen endpoints)`` of an agent's or a router's config (``kind``:
    ``"agent"`` or ``"router"``); a bad file raises ``ConfigError`` naming it."""
    from agent.config import ConfigError, read_toml
    from agent.transport.router import RouterConfigError, is_router_config, parse_router_config

    data = read_toml(path)
    if is_router_config(data):
        try:
            r = parse_router_config(data, where=str(path))
        except RouterConfigError as err:
            raise ConfigError(str(err)) from None
        return "router", r.id, list(r.listen)
    from agent.commands.agent import listen_endpoints

    cfg = load_config(path)
    return "agent", cfg.agent.id, listen_endpoints(cfg)


def main(argv: list[str] | None = None) -> int:
    """``launch.py HOST.toml...``: run the agents until they end or until SIGTERM, SIGINT
    (Ctrl-C) or SIGHUP, then stop them cleanly (SIGTERM, SIGKILL after ``--stop-timeout``).
    Should the launcher itself die, its agents stop on their own (``agent.lifeline``).
    Exit status: 0 when every agent ended cleanly, 1 when one failed or had to be killed,
    2 when nothing was started (a bad config, a port already held)."""
    import argparse

    ap = argparse.ArgumentParser(description="start one magicmap agent process per host config "
                                 "(and one Zenoh router per router config, first)")
    ap.add_argument("configs", nargs="+", type=Path)
    ap.add_argument("--logs", type=Path, default=Path("var/logs"))
    ap.add_argument("--sim-start-delay", type=float, default=None,
                    help="for sim-clock configs: simulated time 0 this many wall seconds from now")
    ap.add_argument("--stop-timeout", type=float, default=20.0,
                    help="wall seconds agents get to stop before SIGKILL (default 20)")
    args = ap.parse_args(argv)
    from agent.config import ConfigError

    try:
        busy = busy_listeners(args.configs)
    except ConfigError as err:
        print(f"launch: nothing started; bad config\n{err}", file=sys.stderr)
        return 2
    if busy:
        print("launch: nothing started; another process holds these listen ports:\n  "
              + "\n  ".join(busy), file=sys.stderr)
        return 2
    start = time.time() + args.sim_start_delay if args.sim_start_delay is not None else None
    fleet = Fleet(args.configs, args.logs, clock_start=start)

    stop_signal: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        stop_signal.append(signal.Signals(signum).name)  # the main loop sees it within 0.5 s

    old = {sig: signal.signal(sig, on_signal)
           for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    try:
        fleet.start()
        pids = ", ".join(f"{aid} (pid {a.proc.pid})" for aid, a in fleet.agents.items() if a.proc)
        print(f"started {pids}; logs in {args.logs}/ (Ctrl-C or SIGTERM stops)", flush=True)
        while not stop_signal and any(fleet.alive().values()):
            time.sleep(0.5)
        print(f"{stop_signal[0]}: stopping..." if stop_signal else "every agent has exited",
              flush=True)
    finally:
        codes = fleet.stop(args.stop_timeout)  # further signals only add to stop_signal
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print("exit codes: " + ", ".join(f"{k}={v}" for k, v in codes.items()), flush=True)
    return 0 if all(c == 0 for c in codes.values()) else 1
