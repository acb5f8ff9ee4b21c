"""Router configs: the shipped deploy/routers files are valid and joined only through routers;
a bad router config names the file and field; the launcher starts routers before agents."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.config import ConfigError, load_config
from agent.demo.launcher import Fleet, read_host_config
from agent.transport.router import RouterConfigError, load_router_config

ROOT = Path(__file__).resolve().parents[2]
ROUTERS = ROOT / "deploy" / "routers"


def test_shipped_topology_goes_only_through_routers() -> None:
    routers = {p.stem: load_router_config(p) for p in ROUTERS.glob("router-*.toml")}
    assert set(routers) == {"router-a", "router-b", "router-gcs"}
    router_listen = {ep for r in routers.values() for ep in r.listen}
    agents = [load_config(p) for p in sorted(ROUTERS.glob("*.toml"))
              if not p.stem.startswith("router-")]
    assert {a.agent.id for a in agents} == {"gcs", "r1", "r2"}
    sites = set()
    for a in agents:
        assert a.zenoh.mode == "client" and not a.zenoh.listen
        assert a.zenoh.connect and set(a.zenoh.connect) <= router_listen
        assert a.fleet.name == "routed" and not a.zenoh.multicast_scouting
        sites.add(a.zenoh.connect[0])
    assert len(sites) == 3  # robots on two networks, the GCS on a third
    for r in routers.values():  # the routers reach each other
        assert set(r.connect) <= router_listen - set(r.listen)


def test_bad_router_config_names_file_and_field(tmp_path: Path) -> None:
    p = tmp_path / "r.toml"
    p.write_text('[router]\nid = "x"\nlisten = ["tcp/127.0.0.1:1"]\nleese_s = 3\n')
    with pytest.raises(RouterConfigError, match=r"r\.toml: router\.leese_s: unknown field"):
        load_router_config(p)
    p.write_text('[router]\nid = "x"\nlisten = []\n[zenoh]\n')
    with pytest.raises(RouterConfigError, match="zenoh: unknown section"):
        load_router_config(p)
    with pytest.raises(ConfigError, match="router.listen"):
        p.write_text('[router]\nid = "x"\nlisten = []\n')
        read_host_config(p)


def test_launcher_starts_routers_first(tmp_path: Path) -> None:
    paths = sorted(ROUTERS.glob("*.toml"))  # gcs, r1, r2, router-a, ...: agents sort first
    fleet = Fleet(paths, tmp_path / "logs")
    kinds = [a.kind for a in fleet.agents.values()]
    assert kinds == ["router"] * 3 + ["agent"] * 3
    cmd = fleet._command(fleet.agents["router-a"])
    assert cmd[-3:] == ["router", "--config", str(ROUTERS / "router-a.toml")]
