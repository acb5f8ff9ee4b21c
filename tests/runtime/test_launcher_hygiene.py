"""Process hygiene with real processes: the launcher stops its agents on SIGTERM/SIGINT and on
its own death (no orphans), an agent stopped by SIGTERM leaves a consistent store that a
restart resumes, and a second launch on busy ports names the agent that holds them.

Every wait is bounded; every process started here is killed in ``finally`` if still alive.
"""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.demo.launcher import Fleet, fleet_configs, free_ports, write_configs
from agent.demo.observer import FleetObserver
from agent.store import Store
from protocol import envelope, keys

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
LAUNCH = ROOT / "deploy" / "launch.py"


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_for(pred, timeout_s: float, what: str, period_s: float = 0.3):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def small_fleet(tmp_path: Path, robots: list[str], tag: str) -> tuple[str, list, list[Path]]:
    from agent.sim import load_scenario

    sc = load_scenario("small")
    fleet = f"{tag}-{time.time_ns() % 10**9}"
    configs = fleet_configs(
        fleet=fleet, scenario="small", robots=robots, datum=tuple(sc.datum),
        store_dir=tmp_path / "store", ports=free_ports(len(robots) + 1),
        clock={"kind": "sim", "start_wall": time.time() + 3.0, "scale": 4.0},
        cycle={"matcher": False})
    return fleet, configs, write_configs(configs, tmp_path / "hosts")


def launch(paths: list[Path], logs: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(LAUNCH), *map(str, paths), "--logs", str(logs),
                             "--stop-timeout", "30"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def started_pids(proc: subprocess.Popen) -> dict[str, int]:
    """The agents' pids from the launcher's ``started ...`` line."""
    line = proc.stdout.readline()  # the launcher prints it at once after the Popen calls
    pids = dict(re.findall(r"([\w-]+) \(pid (\d+)\)", line))
    assert pids, line
    return {k: int(v) for k, v in pids.items()}


def agents_up(logs: Path, ids) -> bool:
    return all((logs / f"{a}.log").exists() and " up in fleet " in (logs / f"{a}.log").read_text()
               for a in ids)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_launcher_signal_stops_every_agent(tmp_path: Path, sig: signal.Signals) -> None:
    _, configs, paths = small_fleet(tmp_path, ["r1"], "hyg-sig")
    logs = tmp_path / "logs"
    proc = launch(paths, logs)
    pids: dict[str, int] = {}
    try:
        pids = started_pids(proc)
        assert set(pids) == {"gcs", "r1"}
        wait_for(lambda: agents_up(logs, pids), 90, "both agents up")
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        assert f"{sig.name}: stopping" in out and "gcs=0" in out and "r1=0" in out, out
        assert not [a for a, p in pids.items() if alive(p)]
        for cfg in configs:  # each agent ran its shutdown: summary written, store closed
            assert Path(cfg.store.path).with_suffix(".summary.json").exists()
            with Store(cfg.store.path) as st:
                assert st.integrity_check() == "ok"
    finally:
        kill_all([*pids.values(), proc.pid])


def test_launcher_death_leaves_no_orphans(tmp_path: Path) -> None:
    _, configs, paths = small_fleet(tmp_path, ["r1"], "hyg-kill")
    router = tmp_path / "hosts" / "router-x.toml"  # a router process goes the same way
    router.write_text(f'[router]\nid = "router-x"\nlisten = ["tcp/127.0.0.1:{free_ports(1)[0]}"]\n')
    logs = tmp_path / "logs"
    proc = launch([*paths, router], logs)
    pids: dict[str, int] = {}
    try:
        pids = started_pids(proc)
        assert set(pids) == {"gcs", "r1", "router-x"}
        wait_for(lambda: agents_up(logs, ["gcs", "r1"]) and
                 " up (zid " in (logs / "router-x.log").read_text(), 90, "everything up")
        proc.kill()  # SIGKILL: the launcher runs no code at all
        proc.wait(10)
        wait_for(lambda: not any(alive(p) for p in pids.values()), 60,
                 f"{sorted(pids)} to stop after their launcher died")
        assert "the launcher is gone: stopping" in (logs / "router-x.log").read_text()
        for a, cfg in zip(["gcs", "r1"], configs, strict=True):
            assert "the launcher is gone: stopping" in (logs / f"{a}.log").read_text()
            assert Path(cfg.store.path).with_suffix(".summary.json").exists()
            with Store(cfg.store.path) as st:
                assert st.integrity_check() == "ok"
    finally:
        kill_all([*pids.values(), proc.pid])


def test_second_launch_names_the_holder(tmp_path: Path) -> None:
    _, configs, paths = small_fleet(tmp_path, ["r1"], "hyg-busy")
    gcs_path = paths[0]
    first = Fleet([gcs_path], tmp_path / "logs1")
    first.start()
    try:
        holder = first.agents["gcs"].proc.pid
        wait_for(lambda: agents_up(tmp_path / "logs1", ["gcs"]), 90, "the first GCS up")
        # the whole launcher refuses before starting anything
        second = subprocess.run([sys.executable, str(LAUNCH), *map(str, paths), "--logs",
                                 str(tmp_path / "logs2")], cwd=ROOT, capture_output=True,
                                text=True, timeout=120)
        assert second.returncode == 2, second.stdout + second.stderr
        assert "nothing started" in second.stderr
        assert f"pid {holder}" in second.stderr and str(gcs_path) in second.stderr, second.stderr
        assert not (tmp_path / "logs2").exists()
        # one agent on its own, on the held port with a store of its own, says the same
        twin = tmp_path / "twin.toml"
        twin.write_text(gcs_path.read_text().replace(str(configs[0].store.path),
                                                     str(tmp_path / "twin.sqlite")))
        alone = subprocess.run([sys.executable, "-m", "agent.cli", "agent", "--config",
                                str(twin)], cwd=ROOT, capture_output=True, text=True,
                               timeout=120)
        assert alone.returncode == 2, alone.stderr
        assert f"pid {holder}" in alone.stderr and str(gcs_path) in alone.stderr, alone.stderr
        assert first.alive()["gcs"]
    finally:
        codes = first.stop(30)
    assert codes["gcs"] == 0


def own_grids(obs: FleetObserver, robot: str) -> int:
    d = obs.digest(robot, timeout_s=2.0)
    if d is None:
        return 0
    return sum(1 for k in d.entries
               if keys.parse(k).kind is keys.Kind.SUBMAP_GRID and keys.parse(k).robot == robot)


def test_sigterm_leaves_a_consistent_store_that_resumes(tmp_path: Path) -> None:
    fleet, configs, paths = small_fleet(tmp_path, ["r1"], "hyg-term")
    robot = configs[1]
    store_path = Path(robot.store.path)
    agents = Fleet([paths[1]], tmp_path / "logs")
    log = tmp_path / "logs" / "r1.log"
    agents.start()
    try:
        with FleetObserver(fleet, robot.zenoh.listen) as obs:
            wait_for(lambda: own_grids(obs, "r1") >= 2, 120, "two submaps before SIGTERM", 1.0)
        codes = agents.stop(60)  # SIGTERM while the robot maps
        assert codes["r1"] == 0, log.read_text()[-3000:]
        # committed and checkpointed: no WAL left to replay, every payload whole and valid
        wal = Path(f"{store_path}-wal")
        assert not wal.exists() or wal.stat().st_size == 0
        with Store(store_path) as st:
            assert st.integrity_check() == "ok"
            held = st.revisions(keys.fleet_prefix(fleet))
            seq_before = st.current_seq("r1")
            for k in held:
                envelope.decode(st.get(k).payload, key_expr=k)
        with sqlite3.connect(store_path) as db:  # the raw file agrees
            assert db.execute("SELECT count(*) FROM items").fetchone()[0] == len(held)
        assert held and seq_before > 0
        # a restart resumes every item it held, and numbers on from where it stopped
        agents.start()
        wait_for(lambda: re.search(r"resumed (\d+) items", log.read_text()), 90, "the resume")
        resumed = int(re.findall(r"resumed (\d+) items", log.read_text())[-1])
        assert resumed == len(held)
        codes = agents.stop(60)
        assert codes["r1"] == 0
        with Store(store_path) as st:
            after = st.revisions(keys.fleet_prefix(fleet))
            assert all(after.get(k, -1) >= rev for k, rev in held.items())
            assert st.current_seq("r1") >= seq_before
    finally:
        agents.stop(30)
