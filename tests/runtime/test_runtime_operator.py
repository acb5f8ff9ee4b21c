"""Operator constraints and queries against a live agent process over Zenoh: a pinned pose
published by ``magicmap operator`` is stored and applied by the GCS, which answers ``query``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from agent.cli import main
from agent.demo.launcher import Fleet, fleet_configs, free_ports, write_configs
from agent.security.material import new_fleet_material

pytestmark = pytest.mark.slow


def test_operator_fixed_pose_reaches_the_gcs_graph(tmp_path: Path, capsys) -> None:
    fleet = f"op-{time.time_ns() % 10**9}"
    material = new_fleet_material(tmp_path / "keys", fleet, {"gcs": "master", "ops": "operator"})
    configs = fleet_configs(fleet=fleet, scenario="small", robots=[], datum=(0.0, 0.0),
                            store_dir=tmp_path / "store", ports=free_ports(1),
                            material=material.root)
    paths = write_configs(configs, tmp_path / "hosts")
    host = str(paths[0])
    with Fleet(paths, tmp_path / "logs"):
        code = main(["operator", "add-constraint", "--fix", "r1/0", "--pose", "12.5,-3,90",
                     "--sigma", "0.01", "--id", "op-test", "--config", host])
        assert code == 0, capsys.readouterr()
        assert "op-test: published and held by gcs" in capsys.readouterr().out
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            assert main(["query", "graph", "--json", "--config", host]) == 0
            snap = json.loads(capsys.readouterr().out)
            if snap["nodes"] and snap["lockdowns"]:
                break
            time.sleep(0.5)
        (node,) = snap["nodes"]
        assert (node["robot"], node["seq"]) == ("r1", 0)
        np.testing.assert_allclose(node["pose"], [12.5, -3.0, np.pi / 2], atol=1e-6)
        assert snap["constraint_kinds"] == {"operator": 1}
        # nothing mapped yet: the map query says so instead of returning an empty picture
        assert main(["query", "map", "--out", str(tmp_path / "m.png"), "--timeout", "3",
                     "--config", host]) == 1
        assert main(["query", "digest", "--config", host]) == 0
        assert "operator/constraints/op-test" in capsys.readouterr().out


def test_operator_input_errors_are_reported(capsys) -> None:
    assert main(["operator", "add-constraint", "--fix", "r1-0", "--pose", "1,2,3",
                 "--fleet", "x", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "ROBOT/SEQ" in capsys.readouterr().err
    assert main(["operator", "add-constraint", "--between", "r1/1", "r2/2",
                 "--fleet", "x", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "needs --z" in capsys.readouterr().err
    assert main(["query", "graph"]) == 2
    assert "which fleet" in capsys.readouterr().err
    assert main(["query", "graph", "--fleet", "x", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "needs an identity" in capsys.readouterr().err
