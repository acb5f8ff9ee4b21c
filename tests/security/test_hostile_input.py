"""Hostile input: a publisher floods every key of the key-space with garbage, truncated,
oversized, wrong-version, NaN-filled and key-mismatched payloads; the agents keep running, their
graphs and stores do not change, every kind is counted, and the log stays bounded."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from agent.demo.launcher import Fleet, free_ports
from agent.demo.observer import FleetObserver
from protocol import envelope, keys
from protocol.messages import Constraint
from tests.support.fleet_support import host_config, seed_items, unique_fleet, wait_for, write_store
from tests.support.netns_support import ROOT

pytestmark = pytest.mark.slow

SECONDS, RATE = 4.0, 1500.0


def _state(obs: FleetObserver, agent: str):
    g = obs.graph(agent, timeout_s=5.0)
    d = obs.digest(agent, compact=True, timeout_s=5.0)
    if g is None or d is None:
        return None
    nodes = {(n["robot"], n["seq"]): tuple(round(v, 6) for v in n["pose"]) for n in g["nodes"]}
    return {"hash": d.hash, "count": d.count, "nodes": nodes, "edges": len(g["edges"]),
            "stats": g.get("stats", {})}


def test_agents_reject_a_flood_of_bad_payloads_and_stay_unchanged(tmp_path):
    fleet = unique_fleet("h")
    items = seed_items(fleet, "r1", n=3)
    ids = ["gcs", "g2"]
    ports = free_ports(2)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports]
    paths = []
    for i, aid in enumerate(ids):
        write_store(tmp_path / f"{aid}.sqlite", items)
        paths.append(host_config(tmp_path, fleet, aid, eps[i], eps[:i]))
    fleet_procs = Fleet(paths, tmp_path / "logs")
    fleet_procs.start()
    try:
        with FleetObserver(fleet, eps) as obs:
            before = {a: wait_for(lambda a=a: _state(obs, a), 40.0) for a in ids}
            assert all(before.values()), "agents did not come up"
            assert before["gcs"]["hash"] == before["g2"]["hash"]
            assert len(before["gcs"]["nodes"]) == 3
            t0 = time.monotonic()
            res = subprocess.run(
                [sys.executable, "-m", "deploy.netns.hostile", "--fleet", fleet,
                 *sum((["--connect", e] for e in eps), []), "--seconds", str(SECONDS),
                 "--rate", str(RATE), "--robot", "r1", "--robot", "r2",
                 *sum((["--agent", a] for a in ids), [])],
                cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert res.returncode == 0, res.stderr[-2000:]
            sent = json.loads(res.stdout.strip().splitlines()[-1])
            attack_s = time.monotonic() - t0
            assert sent["total"] > 0.5 * SECONDS * RATE * 0.5, sent
            assert set(sent["messages"]) >= {"garbage", "truncated", "oversized",
                                             "wrong-version", "nan", "key-mismatch"}
            time.sleep(1.0)
            assert all(fleet_procs.alive().values()), "an agent died under hostile input"
            after = {a: wait_for(lambda a=a: _state(obs, a), 20.0) for a in ids}
            for a in ids:
                assert after[a]["hash"] == before[a]["hash"], f"{a}: store changed"
                assert after[a]["count"] == before[a]["count"]
                assert after[a]["nodes"] == before[a]["nodes"], f"{a}: graph changed"
                assert after[a]["edges"] == before[a]["edges"]
                rejects = after[a]["stats"].get("rejects", {})
                for reason in ("msgpack", "version", "schema", "key-mismatch", "size"):
                    assert rejects.get(reason, 0) > 0, (a, reason, rejects)
                counted = sum(rejects.values())
                overflow = after[a]["stats"].get("transport", {}).get("rx_overflow", 0)
                # every payload on an item key is rejected (or shed by the bounded rx queue)
                assert counted + overflow >= 0.5 * sent["total"], (counted, overflow, sent)
            # still a working fleet member: a genuine new item is stored by both
            gps = Constraint(id="gps:r1:1", kind="gps", frm=("r1", 1), z=(5.0, 2.0, 0.1),
                             information=((25.0, 0, 0), (0, 25.0, 0), (0, 0, 100.0)),
                             stamp=50.0, origin="r1")
            key = envelope.key_for(fleet, gps)
            obs.session.put(key, envelope.encode(gps, "r1", 99, 50.0))
            grown = wait_for(lambda: all((_state(obs, a) or {}).get("count") ==
                                         before[a]["count"] + 1 for a in ids), 10.0)
            assert grown, "agents stopped accepting genuine input after the attack"
    finally:
        fleet_procs.stop()
    for a in ids:
        log = (tmp_path / "logs" / f"{a}.log").read_text(errors="replace")
        lines = [ln for ln in log.splitlines() if "rejected" in ln]
        # one summary line per 10 s interval (agent.rejects.RejectLog), never per message
        assert len(lines) <= attack_s / 10.0 + 3, (len(lines), sent["total"])
        assert any("payloads in" in ln and "e.g." in ln for ln in lines)
    print(f"\nhostile: log lines {len(lines)}; {sent['total']} payloads in {attack_s:.1f} s "
          f"({sent['rate']:.0f}/s) on {sent['keys']} keys; per kind {sent['messages']}; "
          f"rejects gcs={after['gcs']['stats'].get('rejects')}")
    assert keys.fleet_prefix(fleet)
