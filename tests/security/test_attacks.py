"""The attack suite: real agent processes of a secured fleet on loopback Zenoh, attacked by

* a robot with its own valid identity (``r3``) forging lockdowns, other robots' submaps and
  constraints, and operator constraints - by put, by resync reply (its own agent process
  serves a doctored store through the real resync protocol), and by replaying recorded
  genuine traffic, each alone and in frames (``protocol.frames``: r3's own, in others'
  names, a genuine frame replayed);
* an outsider with no identity flooding items of 2,000 made-up robots;
* ``r3`` again after a roster update revoked it, publishing on.

Victims: the master ``gcs``, a GCS ``g2`` and a robot ``r1``. Target: zero accepted anywhere
(every victim's store digest unchanged), every agent alive, every attack counted by reason.

Run twice: ``layers="zenoh+app"`` (mTLS, deny-by-default ACL, signatures: what a deployment
runs) and ``layers="app"`` (plain TCP links, no ACL: the envelope signatures and the
authorisation policy alone), so each layer is shown to hold on its own. The network itself is
not part of any attack here (loopback only, no namespace needed).
"""

from __future__ import annotations

import json
import time

import msgpack
import pytest
import zenoh

from agent.demo.launcher import Fleet, free_ports
from agent.demo.observer import FleetObserver
from agent.security.material import load_signer, new_fleet_material, update_fleet
from agent.security.runtime import Identity
from agent.security.zenoh_security import apply_security, for_agent, tls_endpoints
from protocol import envelope, frames, keys
from protocol.messages import Constraint, Lockdown, SubmapMeta
from tests.support.fleet_support import host_config, seed_items, unique_fleet, wait_for, write_store

pytestmark = pytest.mark.slow

ROLES = {"gcs": "master", "g2": "gcs", "r1": "robot", "r2": "robot", "r3": "robot",
         "ops": "operator"}
VICTIMS = ["gcs", "g2", "r1"]
INFO = ((25.0, 0.0, 0.0), (0.0, 25.0, 0.0), (0.0, 0.0, 100.0))


def resigned(items, signer):
    out = []
    for k, rev, data in items:
        env = envelope.decode(data, key_expr=k)
        out.append((k, rev, envelope.encode(env.body, env.sender, env.seq, env.stamp,
                                            signer=signer)))
    return out


def forgeries(fleet: str, s: dict, seq0: int) -> list[tuple[str, int, bytes]]:
    """What r3 forges, each with a revision above the genuine one (so resync wants it):
    (key, revision, envelope). Per body: signed as itself (revision 99), unsigned in the
    rightful sender's name (99), and signed by r3 in that name (100: what its store keeps
    and its resync serves)."""
    n = iter(range(seq0, seq0 + 1000))
    lock = Lockdown(robot="r1", seq=0, pose=(9.0, 9.0, 1.0), epoch=99, stamp=60.0)
    meta = SubmapMeta(robot="r1", seq=0, revision=99, opened=0.0, updated=60.0, width=8,
                      height=8, resolution=0.1, origin=(0.0, 0.0), closed=True)
    odo = Constraint(id="odometry:r1:0:r1:1", kind="odometry", frm=("r1", 0), to=("r1", 1),
                     z=(9.0, 0.0, 0.0), information=INFO, stamp=60.0, origin="r1",
                     revision=99)
    gps2 = Constraint(id="gps:r2:0", kind="gps", frm=("r2", 0), z=(50.0, 50.0, 0.0),
                      information=INFO, stamp=60.0, origin="r2", revision=99)
    oper = Constraint(id="op:fix:r1:0", kind="operator", frm=("r1", 0), z=(40.0, 0.0, 0.0),
                      information=INFO, stamp=60.0, origin="ops", revision=99)
    match_as_other = Constraint(id="match:r1:0:r2:0", kind="match", frm=("r1", 0),
                                to=("r2", 0), z=(1.0, 1.0, 0.0), information=INFO,
                                stamp=60.0, origin="g2", revision=99)
    out = []
    for body in (lock, meta, odo, gps2, oper, match_as_other):
        k = envelope.key_for(fleet, body)
        claimed = body.origin if isinstance(body, Constraint) else {Lockdown: "gcs"}.get(
            type(body), "r1")
        field = "epoch" if isinstance(body, Lockdown) else "revision"
        later = body.model_copy(update={field: 100})
        out.append((k, 99, envelope.encode(body, "r3", next(n), 60.0, signer=s["r3"])))
        out.append((k, 99, envelope.encode(body, claimed, next(n), 60.0)))
        out.append((k, 100, envelope.encode(later, claimed, next(n), 60.0, signer=s["r3"])))
    return out


def session_conf(eps: list[str], material=None, agent: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps(eps))
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("scouting/multicast/enabled", "false")
    if material is not None:  # a compromised host: its own certificate, no ACL of its own
        apply_security(c, for_agent(material.root, agent, material.fleet, {}))
    return c


def state(obs: FleetObserver, agent: str):
    d = obs.digest(agent, timeout_s=5.0)
    g = obs.graph(agent, timeout_s=5.0)
    if d is None or g is None:
        return None
    return {"hash": d.hash, "entries": dict(d.all_entries()), "stats": g.get("stats", {})}


@pytest.mark.parametrize("layers", ["zenoh+app", "app"])
def test_no_forgery_replay_flood_or_revoked_robot_gets_in(tmp_path, layers):
    tls = layers == "zenoh+app"
    fleet = unique_fleet("x")
    m = new_fleet_material(tmp_path / "keys", fleet, ROLES)
    s = {a: load_signer(m.signing_key(a), a) for a in ROLES}
    genuine = resigned(seed_items(fleet, "r1", n=3), s["r1"])
    lock = Lockdown(robot="r1", seq=0, pose=(1.0, 2.0, 0.1), epoch=1, stamp=5.0)
    genuine.append((envelope.key_for(fleet, lock), 1,
                    envelope.encode(lock, "gcs", 1, 5.0, signer=s["gcs"])))
    r3_meta = SubmapMeta(robot="r3", seq=0, revision=1, opened=0.0, updated=5.0, width=8,
                         height=8, resolution=0.1, origin=(0.0, 0.0), closed=False)
    r3_early = (envelope.key_for(fleet, r3_meta), 1,
                envelope.encode(r3_meta, "r3", 10, 5.0, signer=s["r3"]))
    genuine.append(r3_early)
    forged = forgeries(fleet, s, seq0=100)

    ids = [*VICTIMS, "r3"]
    eps = [f"tcp/127.0.0.1:{p}" for p in free_ports(len(ids))]
    sec = {"material": str(m.root), "zenoh_tls": tls, "roster_poll_s": 0.5}
    paths = []
    (tmp_path / "empty.clf").write_text("")  # robots with a sensor log that ends at once
    for i, aid in enumerate(ids):
        # r3's agent is the compromised robot: its store also holds the forgeries, which its
        # resync serves to anyone who asks (its own gate refuses them at start: counted)
        write_store(tmp_path / f"{aid}.sqlite", genuine + (forged if aid == "r3" else []))
        paths.append(host_config(
            tmp_path, fleet, aid, eps[i], eps[:i], role="robot" if aid[0] == "r" else "gcs",
            master=aid == "gcs", extra={"security": sec, "resync": {"period_s": 2.0}},
            sensors={"source": "carmen", "path": str(tmp_path / "empty.clf")}
            if aid[0] == "r" else None))
    procs = Fleet(paths, tmp_path / "logs")
    procs.start()
    ops = Identity(m.root, "ops", fleet)
    try:
        with FleetObserver(fleet, eps, identity=ops if tls else None) as obs:
            # the master settles its lockdowns for the seeded map first: then nothing but an
            # accepted attack may change any store
            def settled():
                a = {v: state(obs, v) for v in VICTIMS}
                if not all(a.values()):
                    return None
                time.sleep(2.0)
                b = {v: state(obs, v) for v in VICTIMS}
                same = all(b[v] and b[v]["hash"] == a[v]["hash"] for v in VICTIMS)
                return b if same else None
            before = wait_for(settled, 90.0, step_s=0.5)
            assert before, "the victims did not come up, or did not settle"
            for v in VICTIMS:
                assert set(k for k, _, _ in genuine) <= set(before[v]["entries"]), v
                assert all(before[v]["entries"].get(k, -1) < rev for k, rev, _ in forged), v

            # 1. resync replies: every victim's resync rounds with r3 (when it joined, then
            # every 2 s) fetch the doctored items its digest lists: refused, not stored
            def refused_resync():
                st = {v: state(obs, v) for v in VICTIMS}
                return all(x and x["stats"]["rejects"].get("signature", 0) >= 6
                           for x in st.values()) and st
            assert wait_for(refused_resync, 60.0, step_s=1.0), "no resync rounds with r3"

            attacker = zenoh.open(session_conf(tls_endpoints(eps) if tls else eps,
                                               m if tls else None, "r3"))
            outsider = zenoh.open(session_conf(eps))
            wait_for(lambda: bool(list(outsider.info.peers_zid())), 5.0)
            try:
                # the attacker's session reaches every agent and learns their subscriptions
                assert wait_for(lambda: len(list(attacker.info.peers_zid())) >= len(ids), 20.0)
                time.sleep(1.0)
                # 2. forgeries by put, as r3 and in others' names
                for _ in range(3):
                    for k, _, data in forged:
                        attacker.put(k, data)
                # 2b. the same in frames (protocol.frames, one signature for several): r3's
                # own frame of what it may not publish, and frames in others' names that r3
                # signed (on their frame keys, and on its own)
                sealed: dict[str, list] = {}
                for k, _, data in forged:
                    env = msgpack.unpackb(data, raw=False)
                    if "h" in env:
                        sealed.setdefault(env["s"], []).append((k, data))
                prefix = keys.fleet_prefix(fleet)
                for _ in range(3):
                    for name, entries in sealed.items():
                        frame = frames.seal(name, prefix, entries, s["r3"])
                        attacker.put(frames.frame_key(fleet, name), frame)
                        attacker.put(frames.frame_key(fleet, "r3"), frame)
                # 3. replays of recorded genuine traffic (the master's lockdown included),
                # alone and as a genuine frame of r1's items
                r1_items = [(k, d) for k, _, d in genuine if msgpack.unpackb(d)["s"] == "r1"]
                for _ in range(3):
                    for k, _, data in genuine:
                        attacker.put(k, data)
                    attacker.put(frames.frame_key(fleet, "r1"),
                                 frames.seal("r1", prefix, r1_items, s["r1"]))
                # 4. an outsider floods 2,000 robots (no identity: unsigned, or self-made)
                own = load_signer(new_fleet_material(tmp_path / "outsider", fleet,
                                                     {"x0": "robot"}).signing_key("x0"), "x0")
                for i in range(2000):
                    body = SubmapMeta(robot=f"x{i}", seq=0, revision=1, opened=0.0,
                                      updated=1.0, width=8, height=8, resolution=0.1,
                                      origin=(0.0, 0.0), closed=True)
                    k = envelope.key_for(fleet, body)
                    outsider.put(k, envelope.encode(body, f"x{i}", 1, 1.0))
                    outsider.put(k, envelope.encode(body, f"x{i}", 2, 1.0, signer=own))
                if tls:
                    assert not list(outsider.info.peers_zid()), "no identity, yet a session"
                else:
                    assert list(outsider.info.peers_zid())
                time.sleep(2.0)
                # 5. revoke r3 and let it publish on: its newer pose is refused everywhere
                update_fleet(m.root, revoke=["r3"])
                assert wait_for(lambda: all(
                    (state(obs, v) or {}).get("stats", {}).get("security", {})
                    .get("roster_version") == 2 for v in VICTIMS), 30.0)
                for i in range(5):
                    later = r3_meta.model_copy(update={"revision": 2 + i, "updated": 90.0})
                    attacker.put(envelope.key_for(fleet, later),
                                 envelope.encode(later, "r3", 5000 + i, 90.0, signer=s["r3"]))
                time.sleep(3.0)  # and at least one more resync round with r3
            finally:
                attacker.close()
                outsider.close()
            alive = procs.alive()
            after = {v: state(obs, v) for v in VICTIMS}
    finally:
        codes = procs.stop()
    assert all(alive.values()), alive
    assert all(c == 0 for c in codes.values()), codes
    for v in VICTIMS:
        assert after[v]["hash"] == before[v]["hash"], f"{v}: store changed by an attack"
        assert after[v]["entries"].get(r3_early[0]) == 1, f"{v}: r3's earlier meta did not stay"
        assert all(after[v]["entries"].get(k, -1) < rev for k, rev, _ in forged), v
        rej = after[v]["stats"]["rejects"]
        # by resync reply, whatever the layers (replies are allowed to every member)
        assert rej.get("unauthorised", 0) > 0 and rej.get("signature", 0) > 0, (v, rej)
        if tls:  # the victims reopened their Zenoh session on the new roster: from then on
            # r3's puts and replies stop at the link (tests/security/test_acl_reload.py)
            sec = after[v]["stats"]["security"]
            assert sec["acl_version"] == 2 and sec["acl_reopens"] == 1, (v, sec)
        else:  # its own pose key: refused by the envelope check
            assert rej.get("revoked", 0) > 0, (v, rej)
        if not tls:  # without Zenoh's gates every kind reaches the application, and is counted
            assert rej.get("unknown-sender", 0) >= 1000, (v, rej)  # (the rx queue may shed)
            assert rej.get("unsigned", 0) > 0 and rej.get("replay", 0) > 0, (v, rej)
        print(f"\n{layers} {v}: rejects {dict(sorted(rej.items()))}")
    assert keys.fleet_prefix(fleet)
