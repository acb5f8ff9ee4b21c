"""A simulated fleet deployed as ``deploy/routers/`` describes it: sites joined only by routers.

:class:`RoutedFleet` is :class:`~deploy.netns.fleet.NetnsFleet` on a
:class:`~deploy.netns.sites.SitesLab`: the topology (which routers exist, which agent sits at
which site, which router dials which) is read from the shipped configs in ``deploy/routers/``,
each loopback network there (``127.0.N.0/24``) becoming a site LAN of its own, and the routers
also joined by a backbone. Every agent runs in client mode, connected only to its site's
router; routers (``magicmap router``) listen on their LAN and backbone addresses and dial the
routers their config names, on the backbone. The observer sits at the GCS's site, a client of
its router. ``cut_backbone(router, ...)`` takes one site's link to the others down.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from agent.config import load_config, read_toml
from agent.transport.router import RouterOptions, is_router_config, load_router_config
from deploy.netns.fleet import FleetOptions, NetnsFleet, Outage
from deploy.netns.lab import repo_root
from deploy.netns.sites import BACKBONE, SitesLab

ROUTERS_DIR = repo_root() / "deploy" / "routers"
ROUTER_UP_S = 60.0  # wall seconds a router may take to come up (imports on a loaded machine)


def _net_of(endpoint: str) -> tuple[str, int]:
    """``("127.0.1.0/24", port)`` of a ``tcp/127.0.1.1:7470`` locator."""
    hostport = endpoint.split("/", 1)[1]
    host, port = hostport.rsplit(":", 1)
    net = ipaddress.ip_network(f"{host}/24", strict=False)
    return str(net), int(port)


def _host(name: str) -> str:
    return name.replace("-", "_")  # a namespace-safe host name


class Topology:
    """The sites of ``deploy/routers``: routers, agents, and which network each is on."""

    def __init__(self, folder: Path = ROUTERS_DIR) -> None:
        self.routers: dict[str, RouterOptions] = {}
        self.agents: dict[str, Any] = {}
        for p in sorted(Path(folder).glob("*.toml")):
            if is_router_config(read_toml(p)):
                r = load_router_config(p)
                self.routers[r.id] = r
            else:
                cfg = load_config(p)
                self.agents[cfg.agent.id] = cfg
        if not self.routers:
            raise ValueError(f"{folder}: no router configs")
        self.router_net: dict[str, str] = {}
        for rid, r in self.routers.items():
            nets = {_net_of(ep)[0] for ep in r.listen}
            if len(nets) != 1:
                raise ValueError(f"router {rid}: listens on {sorted(nets)}: one network expected")
            self.router_net[rid] = nets.pop()
        by_net = {n: rid for rid, n in self.router_net.items()}
        self.site_router: dict[str, str] = {}  # agent -> the router it is a client of
        for aid, cfg in self.agents.items():
            if cfg.zenoh.mode != "client" or len(cfg.zenoh.connect) != 1:
                raise ValueError(f"agent {aid}: expected a client of exactly one router")
            net = _net_of(cfg.zenoh.connect[0])[0]
            if net not in by_net:
                raise ValueError(f"agent {aid}: {cfg.zenoh.connect[0]} is no router's")
            self.site_router[aid] = by_net[net]
        self._by_listen = {ep: rid for rid, r in self.routers.items() for ep in r.listen}

    def router_of_endpoint(self, endpoint: str) -> str:
        return self._by_listen[endpoint]

    def robots(self) -> list[str]:
        return [a for a, c in self.agents.items() if c.agent.role == "robot"]

    def master(self) -> str:
        return next(a for a, c in self.agents.items() if c.agent.master)

    def sites(self, extra: dict[str, list[str]]) -> dict[str, list[str]]:
        """Site name (the router's id without ``router-``) -> lab hosts there."""
        out: dict[str, list[str]] = {}
        for rid in self.routers:
            site = rid.removeprefix("router-")[:8].replace("-", "_")
            hosts = [_host(rid), *[a for a, r in self.site_router.items() if r == rid]]
            out[site] = hosts + extra.get(rid, [])
        return out


class RoutedFleet(NetnsFleet):
    """``with RoutedFleet(FleetOptions(...), run_dir) as f: ...``: ``opts.robots`` is ignored
    (the topology names the robots and the master)."""

    def __init__(self, opts: FleetOptions, run_dir: Path, topology: Path = ROUTERS_DIR) -> None:
        self.topo = Topology(topology)
        opts = dataclasses.replace(opts, robots=self.topo.robots(), gcs_id=self.topo.master())
        super().__init__(opts, run_dir)
        gcs_router = self.topo.site_router[self.master]
        self.lab = SitesLab(self.topo.sites({gcs_router: ["obs"]}),
                            backbone=[_host(r) for r in self.topo.routers])
        self.router_procs: dict[str, Any] = {}
        self.killed_routers: set[str] = set()  # killed on purpose, not yet restarted

    # --- configs ----------------------------------------------------------------------------

    def router_endpoint(self, rid: str, segment: str | None = None) -> str:
        port = _net_of(self.topo.routers[rid].listen[0])[1]
        return f"tcp/{self.lab.address(_host(rid), segment)}:{port}"

    def _zenoh_section(self, agent: str) -> dict[str, Any]:
        return {"mode": "client", "connect": [self.router_endpoint(self.topo.site_router[agent])],
                "multicast_scouting": False, "shared_memory": False}

    def _router_config(self, rid: str) -> Path:
        r = self.topo.routers[rid]
        listen = [self.router_endpoint(rid), self.router_endpoint(rid, BACKBONE)]
        connect = [self.router_endpoint(self.topo.router_of_endpoint(ep), BACKBONE)
                   for ep in r.connect]
        lines = ["[router]", f'id = "{rid}"', f"listen = {listen!r}".replace("'", '"'),
                 f"connect = {connect!r}".replace("'", '"'), f"lease_s = {r.lease_s!r}",
                 f"retry_max_s = {r.retry_max_s!r}", ""]
        p = self.run_dir / "hosts" / f"{rid}.toml"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("\n".join(lines))
        load_router_config(p)  # the file we wrote is one the router accepts
        return p

    # --- processes --------------------------------------------------------------------------

    def _before_agents(self) -> None:
        for rid in self.topo.routers:
            self._start_router(rid)
        self._wait_routers_up({rid: 1 for rid in self.topo.routers})

    def _router_log(self, rid: str) -> Path:
        return self.run_dir / "logs" / f"{rid}.log"

    def _times_up(self, rid: str) -> int:
        log = self._router_log(rid)
        return log.read_text().count(" up (zid ") if log.exists() else 0

    def _start_router(self, rid: str) -> None:
        env = ["env", "PYTHONUNBUFFERED=1", f"PYTHONPATH={repo_root()}"]
        cfg = self._router_config(rid)
        with open(self._router_log(rid), "ab") as log:
            self.router_procs[rid] = self.lab.popen(
                _host(rid), [*env, sys.executable, "-m", "agent.cli", "router", "--config",
                             str(cfg)], stdout=log, stderr=log, cwd=repo_root())

    def _wait_routers_up(self, need: dict[str, int]) -> None:
        """Until each router's log says it is up ``need[router]`` times (bounded)."""
        end = time.monotonic() + ROUTER_UP_S
        while time.monotonic() < end:
            self.check_alive()
            if all(self._times_up(r) >= n for r, n in need.items()):
                return
            time.sleep(0.2)
        raise TimeoutError(f"routers not up after {ROUTER_UP_S} s; see {self.run_dir}/logs")

    def _start_probe(self) -> None:

        gcs_router = self.topo.site_router[self.master]
        cmd = ["env", f"PYTHONPATH={repo_root()}", "XDG_RUNTIME_DIR=/tmp/magicmap-xdg",
               sys.executable, "-m", "deploy.netns.probe", "--fleet", self.fleet, "--mode",
               "client", "--interval", str(self.opts.probe_interval_s), "--connect",
               self.router_endpoint(gcs_router), *sum((["--agent", a] for a in self.agents), [])]
        err = open(self.run_dir / "logs" / "probe.log", "ab")  # noqa: SIM115
        self._probe = self.lab.popen("obs", cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=err, text=True, cwd=repo_root())
        err.close()
        threading.Thread(target=self._read_probe, daemon=True).start()

    def check_alive(self) -> None:
        dead = [r for r, p in self.router_procs.items()
                if p.poll() is not None and r not in self.killed_routers]
        if dead:
            raise RuntimeError(f"router(s) {dead} exited; see {self.run_dir}/logs/")
        super().check_alive()

    # --- faults -----------------------------------------------------------------------------

    def cut_backbone(self, rid: str, until_s: float, wall_limit_s: float) -> Outage:
        """Take router ``rid``'s link to the other sites down now, back at clock ``until_s``
        (its site's agents keep their router and each other)."""
        self.lab.link_down(_host(rid), BACKBONE)
        self.events.append((self.now(), "backbone_down", rid))
        down_wall = time.time()
        self.wait_until(until_s, wall_limit_s=wall_limit_s)
        self.lab.link_up(_host(rid), BACKBONE)
        self.events.append((self.now(), "backbone_up", rid))
        return Outage(down_wall=down_wall, up_wall=time.time(), up_clock=self.now())

    def kill_router(self, rid: str) -> None:
        """SIGKILL router ``rid`` (by its pid): its site's agents lose their only link."""
        p = self.router_procs[rid]
        self.killed_routers.add(rid)
        p.kill()
        p.wait(10)
        self.events.append((self.now(), "router_kill", rid))

    def restart_router(self, rid: str) -> None:
        before = self._times_up(rid)
        self._start_router(rid)
        self.killed_routers.discard(rid)
        self._wait_routers_up({rid: before + 1})
        self.events.append((self.now(), "router_restart", rid))
