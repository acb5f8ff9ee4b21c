"""End to end: two agent processes of a secured fleet (Zenoh mTLS + ACL, signed envelopes) on
loopback. An operator host with a valid certificate puts constraints under a robot's key:
unsigned, signed with its own key under the robot's name, and signed as itself - all dropped
and counted; the robot's genuine envelope is stored by both, and its replay is dropped. Then
the robot's key is rotated: both agents take the new roster without a restart, store what the
new key signs and refuse the retired key live."""

from __future__ import annotations

import time

import pytest

from agent.demo.launcher import Fleet, free_ports
from agent.demo.observer import FleetObserver
from agent.security.material import load_signer, new_fleet_material, update_fleet
from agent.security.runtime import Identity
from protocol import envelope
from protocol.messages import Constraint
from tests.support.fleet_support import host_config, seed_items, unique_fleet, wait_for, write_store

pytestmark = [pytest.mark.slow]

ROLES = {"gcs": "gcs", "g2": "gcs", "r1": "robot", "ops": "operator"}


def signed_items(items, signer):
    out = []
    for k, rev, data in items:
        env = envelope.decode(data, key_expr=k)
        out.append((k, rev, envelope.encode(env.body, env.sender, env.seq, env.stamp,
                                            signer=signer)))
    return out


def observer(material, agent: str, eps: list[str]) -> FleetObserver:
    """The operator's observer of a secured fleet (mTLS as ``agent``, digests verified)."""
    return FleetObserver(material.fleet, eps, identity=Identity(material.root, agent,
                                                               material.fleet))


def test_secured_fleet_drops_unsigned_forged_unauthorised_and_replayed(tmp_path):
    fleet = unique_fleet("a")
    m = new_fleet_material(tmp_path / "keys", fleet, ROLES)
    r1, ops = load_signer(m.signing_key("r1"), "r1"), load_signer(m.signing_key("ops"), "ops")
    ids = ["gcs", "g2"]
    eps = [f"tcp/127.0.0.1:{p}" for p in free_ports(2)]
    items = signed_items(seed_items(fleet, "r1", n=2), r1)
    paths = []
    for i, aid in enumerate(ids):
        write_store(tmp_path / f"{aid}.sqlite", items)
        paths.append(host_config(tmp_path, fleet, aid, eps[i], eps[:i],
                                 extra={"security": {"material": str(m.root)}}))
    procs = Fleet(paths, tmp_path / "logs")
    procs.start()
    try:
        obs = observer(m, "ops", eps)
        try:
            before = {a: wait_for(lambda a=a: obs.digest(a, compact=True, timeout_s=3), 60)
                      for a in ids}
            assert all(before.values()), "agents did not answer over mTLS"
            assert before["gcs"].count == len(items)
            gps = Constraint(id="gps:r1:1", kind="gps", frm=("r1", 1), z=(5.0, 2.0, 0.1),
                             information=((25.0, 0, 0), (0, 25.0, 0), (0, 0, 100.0)),
                             stamp=50.0, origin="r1")
            k = envelope.key_for(fleet, gps)
            obs.session.put(k, envelope.encode(gps, "r1", 900, 50.0))                  # unsigned
            obs.session.put(k, envelope.encode(gps, "r1", 901, 50.0, signer=ops))      # forged
            mine = gps.model_copy(update={"origin": "ops"})
            obs.session.put(k, envelope.encode(mine, "ops", 902, 50.0, signer=ops))    # not its
            time.sleep(1.0)
            mid = {a: obs.digest(a, compact=True, timeout_s=3) for a in ids}
            assert all(mid[a].hash == before[a].hash for a in ids), "forged data got in"
            good = envelope.encode(gps, "r1", 10_000, 50.0, signer=r1)
            obs.session.put(k, good)
            assert wait_for(lambda: all(obs.digest(a, compact=True, timeout_s=3).count ==
                                        len(items) + 1 for a in ids), 10)
            for _ in range(3):
                obs.session.put(k, good)  # replayed
            # counted as replays under the old roster before the key changes (once rotated,
            # a late replay would be refused for its retired key instead)
            assert wait_for(lambda: all(
                (obs.graph(a, timeout_s=3) or {}).get("stats", {}).get("rejects", {})
                .get("replay", 0) >= 3 for a in ids), 20)
            # r1's signing key rotated: the agents take the new roster without a restart; the
            # new key's envelopes are stored, the retired key's refused live
            update_fleet(m.root, rotate=["r1"])
            new = load_signer(m.signing_key("r1"), "r1")
            assert wait_for(lambda: all(
                (obs.graph(a, timeout_s=3) or {}).get("stats", {}).get("security", {})
                .get("roster_version") == 2 for a in ids), 20)
            old = gps.model_copy(update={"revision": 1})
            obs.session.put(k, envelope.encode(old, "r1", 10_001, 51.0, signer=r1))
            rotated = gps.model_copy(update={"revision": 2})
            obs.session.put(k, envelope.encode(rotated, "r1", 10_002, 52.0, signer=new))
            assert wait_for(lambda: all((obs.digest(a, timeout_s=3).entries or {}).get(k) == 2
                                        for a in ids), 10)
            time.sleep(1.0)
            stats = {a: (obs.graph(a, timeout_s=5) or {}).get("stats", {}) for a in ids}
        finally:
            obs.session.close()
    finally:
        codes = procs.stop()
    for a in ids:
        rej = stats[a].get("rejects", {})
        for reason in ("unsigned", "unauthorised"):
            assert rej.get(reason, 0) >= 1, (a, reason, rej)
        assert rej.get("signature", 0) >= 2, (a, rej)  # the forged one and the retired key
        assert rej.get("replay", 0) >= 3, (a, rej)
    assert all(c == 0 for c in codes.values()), codes
