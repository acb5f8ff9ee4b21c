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
    gcs_web: dict | None = None,
) -> list[AgentConfig]:
    """The GCS's and every robot's config for a simulated fleet (GCS first). The GCS rebuilds
    the global map every ``1 / gcs_map_rate_hz`` clock seconds (robots only when asked);
    ``gcs_web`` is its ``[web]`` section (the operator's console), if any."""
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


@dataclass
class Fleet:
    """Agent processes started from host config files; ``stop()`` ends them (SIGTERM first)."""

    configs: list[Path]
    log_dir: Path
    clock_start: float | None = None
    extra_env: dict[str, str] = field(default_factory=dict)
    agents: dict[str, AgentProcess] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for p in self.configs:
            cfg = load_config(p)  # fail here, before anything starts, on a bad file
            aid = cfg.agent.id
            if aid in self.agents:
                raise ValueError(f"two configs name agent {aid!r}: {self.agents[aid].config}, {p}")
            self.agents[aid] = AgentProcess(Path(p), aid, self.log_dir / f"{aid}.log")

    def _command(self, a: AgentProcess) -> list[str]:
        cmd = [sys.executable, "-m", "agent.cli", "-v", "agent", "--config", str(a.config)]
        if self.clock_start is not None:
            cmd += ["--clock-start", repr(self.clock_start)]
        return cmd

    def start(self, only: str | None = None) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.extra_env}
        env.setdefault("XDG_RUNTIME_DIR", "/tmp/magicmap-xdg")
        for a in self.agents.values():
            if only is not None and a.id != only:
                continue
            with open(a.log, "ab") as log:
                a.proc = subprocess.Popen(self._command(a), stdout=log, stderr=subprocess.STDOUT,
                                          env=env, start_new_session=True)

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
        return {aid: (a.proc.returncode if a.proc else None) for aid, a in self.agents.items()}

    def __enter__(self) -> Fleet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """``launch.py HOST.toml...``: run the agents until Ctrl-C, then stop them cleanly."""
    import argparse

    ap = argparse.ArgumentParser(description="start one magicmap agent process per host config")
    ap.add_argument("configs", nargs="+", type=Path)
    ap.add_argument("--logs", type=Path, default=Path("var/logs"))
    ap.add_argument("--sim-start-delay", type=float, default=None,
                    help="for sim-clock configs: simulated time 0 this many wall seconds from now")
    args = ap.parse_args(argv)
    start = time.time() + args.sim_start_delay if args.sim_start_delay is not None else None
    fleet = Fleet(args.configs, args.logs, clock_start=start)
    fleet.start()
    print(f"started {', '.join(fleet.agents)}; logs in {args.logs}/ (Ctrl-C stops)")
    try:
        while any(fleet.alive().values()):
            time.sleep(1.0)
        print("every agent has exited")
    except KeyboardInterrupt:
        print("stopping...")
    codes = fleet.stop()
    print("exit codes: " + ", ".join(f"{k}={v}" for k, v in codes.items()))
    return 0
