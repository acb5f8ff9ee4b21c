"""Simulation logs: write, read back identically, ground truth, the CLI, and corrupt input."""

from __future__ import annotations

import numpy as np
import pytest

from agent.cli import main
from agent.sensors import GpsFix, LaserScan
from agent.sim import FleetSimulator, load_scenario
from agent.sim.log import (
    LogError,
    encode,
    read_fleet,
    read_ground_truth,
    read_log,
    read_meta,
    write_log,
)


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("simlog")
    sim = FleetSimulator(load_scenario("small"), seed=3)
    write_log(sim, out, duration=4.0)
    return out, sim


def test_log_reads_back_exactly_what_the_simulator_produced(log_dir):
    out, sim = log_dir
    for robot in ("r1", "r3"):
        logged = list(read_log(out, robot))
        direct = list(sim.readings(robot, 4.0))
        assert len(logged) == len(direct) > 0
        for a, b in zip(logged, direct, strict=True):
            assert type(a) is type(b) and a.stamp == b.stamp
            if isinstance(a, LaserScan):
                np.testing.assert_array_equal(a.ranges, b.ranges)
                assert a.sensor_pose == b.sensor_pose
            elif isinstance(a, GpsFix):
                assert a.fix == b.fix and a.satellites == b.satellites
                assert (np.isnan(a.easting) and np.isnan(b.easting)) or a.easting == b.easting
            else:
                assert encode(a) == encode(b)
    merged = list(read_fleet(out))
    assert [r.stamp for _, r in merged] == sorted(r.stamp for _, r in merged)
    assert sum(read_meta(out)["counts"].values()) == len(merged)


def test_ground_truth_round_trip(log_dir):
    out, sim = log_dir
    gt = read_ground_truth(out)
    for t in (0.0, 1.234, 3.9):
        np.testing.assert_allclose(gt.pose("r2", t), sim.ground_truth.pose("r2", t))
    np.testing.assert_array_equal(gt.occupancy, sim.ground_truth.occupancy)
    np.testing.assert_array_equal(gt.features, sim.ground_truth.features)
    assert gt.seen.sum() > 0 and gt.datum == sim.scenario.datum
    assert set(gt.mover_positions(1.0)) == {m.name for m in sim.scenario.movers}


def test_cli_writes_a_log(tmp_path, capsys):
    assert main(["sim", "--scenario", "small", "--duration", "1.5", "--seed", "2",
                 "--robots", "r1,r2", "--out", str(tmp_path)]) == 0
    assert "2 robots" in capsys.readouterr().out
    assert read_meta(tmp_path)["robots"] == ["r1", "r2"]
    assert sum(1 for _ in read_log(tmp_path, "r2")) > 0
    assert set(read_ground_truth(tmp_path).trajectories) == {"r1", "r2", "r3"}
    assert main(["sim", "--scenario", "nowhere", "--out", str(tmp_path)]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert main(["sim", "--scenario", "small"]) == 2
    assert "--out DIR is required" in capsys.readouterr().err


def test_bad_logs_raise_errors_naming_the_file(tmp_path, log_dir):
    out, _ = log_dir
    with pytest.raises(LogError, match="no meta.json"):
        list(read_log(tmp_path, "r1"))
    with pytest.raises(LogError, match="no robot 'r9'"):
        list(read_log(out, "r9"))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "meta.json").write_text((out / "meta.json").read_text())
    data = (out / "r1.msgpack.zst").read_bytes()
    (broken / "r1.msgpack.zst").write_bytes(data[: len(data) // 2] + b"\x00garbage" * 50)
    with pytest.raises(LogError, match="r1.msgpack.zst"):
        list(read_log(broken, "r1"))


@pytest.mark.slow
def test_cli_writes_a_phase2_log_the_readers_take(tmp_path):
    assert main(["sim", "--scenario", "phase2", "--duration", "2", "--out", str(tmp_path)]) == 0
    meta = read_meta(tmp_path)
    assert meta["robots"] == [f"r{k}" for k in range(1, 8)]
    scans = [r for r in read_log(tmp_path, "r7") if isinstance(r, LaserScan)]
    assert len(scans) == 20 and len(scans[0].ranges) == 541
    assert read_ground_truth(tmp_path).occupancy.shape == (1600, 2000)
