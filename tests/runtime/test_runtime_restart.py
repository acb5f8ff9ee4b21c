"""A robot agent killed with SIGKILL and restarted resumes from its store: nothing it had
acknowledged is lost, and its envelope and submap sequence numbers continue (never reused)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from agent.demo.launcher import Fleet, fleet_configs, free_ports, write_configs
from agent.demo.observer import FleetObserver
from agent.store import Store
from protocol import envelope, keys

pytestmark = pytest.mark.slow


def own_submaps(obs: FleetObserver, robot: str) -> list[int]:
    """Sequence numbers of the robot's submap grids its store holds (its digest says)."""
    d = obs.digest(robot, timeout_s=2.0)
    if d is None:
        return []
    parsed = [keys.parse(k) for k in d.entries]
    return sorted(p.seq for p in parsed if p.kind is keys.Kind.SUBMAP_GRID and p.robot == robot)


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def test_sigkill_restart_resumes_from_store(tmp_path: Path) -> None:
    from agent.sim import load_scenario

    sc = load_scenario("small")
    fleet = f"restart-{time.time_ns() % 10**9}"
    configs = fleet_configs(
        fleet=fleet, scenario="small", robots=["r1"], datum=tuple(sc.datum),
        store_dir=tmp_path / "store", ports=free_ports(2), duration_s=None,
        clock={"kind": "sim", "start_wall": time.time() + 4.0, "scale": 4.0},
        cycle={"matcher": False})
    robot = configs[1]
    paths = write_configs([robot], tmp_path / "hosts")
    agents = Fleet(paths, tmp_path / "logs")
    store_path = Path(robot.store.path)
    agents.start()
    try:
        with FleetObserver(fleet, robot.zenoh.listen) as obs:
            t0 = time.monotonic()
            wait_for(lambda: len(own_submaps(obs, "r1")) >= 3, 40,
                     "three submaps before the kill")
            print(f"three submaps after {time.monotonic() - t0:.1f} s")
            agents.kill("r1")
            with Store(store_path) as st:
                before = st.revisions(keys.fleet_prefix(fleet))
                seq_before = st.current_seq("r1")
            seqs_before = {keys.parse(k).seq for k in before
                           if keys.parse(k).kind is keys.Kind.SUBMAP_GRID}
            assert before and seq_before > 0
            agents.start(only="r1")
            top = max(seqs_before)
            wait_for(lambda: [s for s in own_submaps(obs, "r1") if s > top], 40,
                     "a new submap after the restart")
    finally:
        codes = agents.stop()
    assert codes["r1"] == 0, (tmp_path / "logs" / "r1.log").read_text()[-3000:]
    with Store(store_path) as st:
        after = st.revisions(keys.fleet_prefix(fleet))
        # nothing acknowledged before the kill is lost or rolled back
        for key, rev in before.items():
            assert after.get(key, -1) >= rev, key
        # envelope numbers continue: everything written after the restart is numbered higher
        new_keys = [k for k in after if k not in before or after[k] > before[k]]
        assert new_keys
        for k in new_keys:
            item = st.get(k)
            env = envelope.decode(item.payload, key_expr=k)
            if env.sender == "r1":
                assert env.seq > seq_before, (k, env.seq, seq_before)
        assert st.current_seq("r1") > seq_before
    # submap numbers continue: the restarted front-end opened new ids, never reused old ones
    new_submaps = {keys.parse(k).seq for k in new_keys
                   if keys.parse(k).kind is keys.Kind.SUBMAP_GRID} - seqs_before
    assert new_submaps and min(new_submaps) > max(seqs_before)
