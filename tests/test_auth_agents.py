"""End to end: two agents of a keyed fleet over Zenoh mTLS + user/password on loopback. A host
holding a fleet certificate but not the fleet key gets nothing in: unsigned, forged and replayed
envelopes are dropped and counted; a correctly signed one is stored by both."""

from __future__ import annotations

import time

import pytest
import zenoh
from fleet_support import host_config, seed_items, unique_fleet, wait_for, write_store

from agent.demo.launcher import Fleet, free_ports
from agent.demo.observer import FleetObserver
from agent.security import load_fleet_key, new_fleet_material
from agent.security.material import openssl_path
from agent.security.zenoh_security import apply_security, for_agent
from protocol import envelope
from protocol.messages import Constraint

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(openssl_path() is None, reason="openssl CLI not installed")]


def _signed(items, key: bytes):
    out = []
    for k, rev, data in items:
        env = envelope.decode(data, key_expr=k)
        out.append((k, rev, envelope.encode(env.body, env.sender, env.seq, env.stamp, key=key)))
    return out


def _observer_conf(material, agent: str, eps: list[str]) -> zenoh.Config:
    import json

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps(eps))
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("scouting/multicast/enabled", "false")
    return apply_security(c, for_agent(material, agent))


def test_keyed_fleet_over_mtls_drops_unsigned_forged_and_replayed(tmp_path):
    fleet = unique_fleet("a")
    m = new_fleet_material(tmp_path / "keys", fleet, ["gcs", "g2", "r1", "ops"])
    key = load_fleet_key(m.path(m.fleet_key))
    ids = ["gcs", "g2"]
    eps = [f"tcp/127.0.0.1:{p}" for p in free_ports(2)]
    tls_eps = ["tls/" + e[4:] for e in eps]
    items = _signed(seed_items(fleet, "r1", n=2), key)
    paths = []
    sec = {"fleet_key": str(m.path(m.fleet_key)), "zenoh_material": str(m.root),
           "masters": ["gcs"]}
    for i, aid in enumerate(ids):
        write_store(tmp_path / f"{aid}.sqlite", items)
        paths.append(host_config(tmp_path, fleet, aid, eps[i], eps[:i],
                                 extra={"security": sec}))
    procs = Fleet(paths, tmp_path / "logs")
    procs.start()
    try:
        # the operator's tools are fleet hosts too: "ops" holds a certificate, not the key
        obs = FleetObserver.__new__(FleetObserver)
        obs.fleet = fleet
        obs.session = zenoh.open(_observer_conf(m, "ops", tls_eps))
        try:
            before = {a: wait_for(lambda a=a: obs.digest(a, compact=True, timeout_s=3), 60)
                      for a in ids}
            assert all(before.values()), "agents did not answer over mTLS"
            assert before["gcs"].count == len(items)
            gps = Constraint(id="gps:r1:1", kind="gps", frm=("r1", 1), z=(5.0, 2.0, 0.1),
                             information=((25.0, 0, 0), (0, 25.0, 0), (0, 0, 100.0)),
                             stamp=50.0, origin="r1")
            k = envelope.key_for(fleet, gps)
            obs.session.put(k, envelope.encode(gps, "r1", 900, 50.0))                 # unsigned
            obs.session.put(k, envelope.encode(gps, "r1", 901, 50.0, key=b"x" * 32))  # forged
            time.sleep(1.0)
            mid = {a: obs.digest(a, compact=True, timeout_s=3) for a in ids}
            assert all(mid[a].hash == before[a].hash for a in ids), "unsigned data got in"
            good = envelope.encode(gps, "r1", 902, 50.0, key=key)
            obs.session.put(k, good)
            assert wait_for(lambda: all(obs.digest(a, compact=True, timeout_s=3).count ==
                                        len(items) + 1 for a in ids), 10)
            for _ in range(3):
                obs.session.put(k, good)  # replayed
            time.sleep(1.0)
            stats = {a: (obs.graph(a, timeout_s=5) or {}).get("stats", {}) for a in ids}
        finally:
            obs.session.close()
    finally:
        codes = procs.stop()
    for a in ids:
        rej = stats[a].get("rejects", {})
        assert rej.get("unsigned", 0) >= 1 and rej.get("signature", 0) >= 1, (a, rej)
        assert rej.get("replay", 0) >= 3, (a, rej)
    assert all(c == 0 for c in codes.values()), codes
