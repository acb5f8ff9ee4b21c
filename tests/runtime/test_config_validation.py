"""Config files: good ones load, bad values are reported with their field and the reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.config import ConfigError, dump_config, load_config, parse_config

GOOD = """
[fleet]
name = "small"
datum = [500000.0, 4000000.0]

[agent]
id = "r1"

[sensors]
source = "sim"
scenario = "small"
robot = "r1"

[zenoh]
listen = ["tcp/127.0.0.1:7451"]
connect = ["tcp/127.0.0.1:7450"]
multicast_scouting = false

[store]
path = "var/r1.sqlite"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "host.toml"
    p.write_text(text)
    return p


def test_good_config_loads_and_resolves_paths(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, GOOD))
    assert cfg.agent.id == "r1" and cfg.agent.role == "robot" and not cfg.agent.master
    assert cfg.fleet.datum == (500000.0, 4000000.0)
    assert cfg.store.path == tmp_path / "var" / "r1.sqlite"
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7450"]
    assert cfg.cycle.rate_hz == 1.0 and cfg.budget.bps == 60_000.0


def test_dump_round_trips(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, GOOD))
    again = load_config(write(tmp_path, dump_config(cfg)))
    assert again == cfg


@pytest.mark.parametrize(
    ("edit", "field", "why"),
    [
        (("[budget]\nbps = -5\n"), "budget.bps", "greater than 0"),
        (("[zenoh]\nlisten = ['127.0.0.1:7447']\n"), "zenoh.listen", "not a Zenoh locator"),
        (("[agent]\nid = 'r 1'\n"), "agent.id", "key chunk"),
        (("[agent]\nid = 'r1'\nrole = 'boat'\n"), "agent.role", "'robot' or 'gcs'"),
        (("[cycle]\nrate_hz = 'fast'\n"), "cycle.rate_hz", "valid number"),
        (("[cycle]\nrtae_hz = 2\n"), "cycle.rtae_hz", "unknown field"),
        (("[sensors]\nsource = 'sim'\nrobot = 'r1'\n"), "sensors", "needs both"),
        (("[clock]\nkind = 'sim'\nscale = 0\n"), "clock.scale", "greater than 0"),
    ],
)
def test_bad_value_names_field_and_reason(tmp_path: Path, edit: str, field: str,
                                          why: str) -> None:
    # Later tables of the same name would be a TOML error, so rebuild the file per case.
    sections = {}
    for block in GOOD.strip().split("\n\n"):
        name, _, body = block.partition("\n")
        sections[name] = body
    name, _, body = edit.partition("\n")
    sections[name] = body
    text = "\n\n".join(f"{n}\n{b}" for n, b in sections.items())
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    msg = str(info.value)
    assert f"host.toml: {field}" in msg and why in msg, msg


def test_role_and_source_must_agree() -> None:
    with pytest.raises(ConfigError, match="GCS has no sensors"):
        parse_config({"agent": {"id": "gcs", "role": "gcs"},
                      "sensors": {"source": "sim", "scenario": "small", "robot": "r1"}})
    with pytest.raises(ConfigError, match="robot needs a sensor source"):
        parse_config({"agent": {"id": "r1"}})
    with pytest.raises(ConfigError, match="agent: required field is missing"):
        parse_config({})


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[agent\nid = 1"))
