"""Zenoh's gates over real sessions on loopback: mutual TLS with certificates of the fleet CA
(names verified on connect), and the access control list that denies by default and allows
each certificate common name only what its role needs (put, delete, query, reply)."""

from __future__ import annotations

import json
import socket
import time
import uuid

import pytest
import zenoh
from cryptography.hazmat.primitives import serialization

from agent.rejects import RejectLog
from agent.security.material import (
    issue_certificate,
    load_ca_certificate,
    new_fleet_material,
)
from agent.security.zenoh_security import (
    SecureTransportOptions,
    ZenohSecurity,
    acl_rules,
    apply_security,
    for_agent,
)

ROLES = {"gcs": "master", "r1": "robot", "r2": "robot", "ops": "operator"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _conf(listen=(), connect=(), sec: ZenohSecurity | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    if sec is not None:
        apply_security(c, sec)
    return c


def _wait(pred, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def _exchange(listener: zenoh.Config, sender: zenoh.Config, fleet: str, puts: list[str],
              deletes: list[str] = (), query: str | None = None,
              control: zenoh.Config | None = None) -> dict:
    """What the listener got when the sender put on ``puts``, deleted ``deletes`` and asked
    the listener's queryable ``query``; and whether the reply came back.

    With ``control`` (a member's config) a control sender first proves the listener is up and
    delivering, so an empty answer means refused, not never listening."""
    got: list[tuple[str, str]] = []
    asked: list[str] = []
    out: dict = {"puts": got, "queries": asked, "replies": [], "connected": False}
    with zenoh.open(listener) as a:
        sub = a.declare_subscriber(f"magicmap/{fleet}/**",
                                   lambda s: got.append((str(s.kind), str(s.key_expr))))
        qk = f"magicmap/{fleet}/agents/gcs/digest"

        def answer(q):
            asked.append(str(q.key_expr))
            q.reply(qk, b"d")

        qa = a.declare_queryable(qk, answer)
        if control is not None:
            ck = f"magicmap/{fleet}/robots/r1/pose"
            with zenoh.open(control) as c:
                assert _wait(lambda: bool(list(c.info.peers_zid()))), "control never connected"
                assert _wait(lambda: (c.put(ck, b"x"), ("SampleKind.PUT", ck) in got)[1]), \
                    "the listener delivered nothing from a member"
            got.clear()
        with zenoh.open(sender) as b:
            out["connected"] = _wait(lambda: bool(list(b.info.peers_zid())), 3.0)
            time.sleep(0.3)  # declarations reach the sender
            for _ in range(2):
                for k in puts:
                    b.put(k, b"x")
                for k in deletes:
                    b.delete(k)
                time.sleep(0.1)
            if query is not None:
                out["replies"] = [str(r.ok.key_expr) for r in b.get(query, timeout=2.0)
                                  if r.ok is not None]
            time.sleep(0.5)
        qa.undeclare()
        sub.undeclare()
    return out


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    root = tmp_path_factory.mktemp("keys")
    fleet = "f" + uuid.uuid4().hex[:8]
    m = new_fleet_material(root / "fleet", fleet, ROLES)
    other = new_fleet_material(root / "other", fleet, {"r1": "robot"})
    # a certificate of the fleet's own CA for a name the roster does not list
    from agent.security.material import _read_private

    ca_key = _read_private(m.path(m.ca_key), "CA key")
    key, cert = issue_certificate(ca_key, load_ca_certificate(m.path(m.ca_cert)), "stranger",
                                  fleet)
    (m.root / "agents/stranger.key").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    (m.root / "agents/stranger.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return m, other


def _sec(m, agent: str, acl: bool = True) -> ZenohSecurity:
    return for_agent(m.root, agent, m.fleet, ROLES if acl else {})


@pytest.mark.slow
def test_mtls_admits_only_certificates_of_the_fleet_ca(material):
    m, other = material
    k = f"magicmap/{m.fleet}/robots/r1/pose"
    for host in ("127.0.0.1", "localhost"):  # both named in every certificate
        ep = [f"tls/{host}:{_port()}"]
        got = _exchange(_conf(ep, sec=_sec(m, "gcs")), _conf(connect=ep, sec=_sec(m, "r1")),
                        m.fleet, [k])
        assert ("SampleKind.PUT", k) in got["puts"], (host, got)
    # another CA's certificate that trusts ours: no session
    outsider = for_agent(other.root, "r1", m.fleet, {}).model_copy(
        update={"ca_cert": m.path(m.ca_cert)})
    ep = [f"tls/127.0.0.1:{_port()}"]
    got = _exchange(_conf(ep, sec=_sec(m, "gcs")), _conf(connect=ep, sec=outsider), m.fleet, [k],
                    control=_conf(connect=ep, sec=_sec(m, "r1")))
    assert got["puts"] == [] and not got["connected"]
    # no TLS at all against a tls/ endpoint
    port = _port()
    got = _exchange(_conf([f"tls/127.0.0.1:{port}"], sec=_sec(m, "gcs")),
                    _conf(connect=[f"tcp/127.0.0.1:{port}"]), m.fleet, [k],
                    control=_conf(connect=[f"tls/127.0.0.1:{port}"], sec=_sec(m, "r1")))
    assert got["puts"] == [] and not got["connected"]


@pytest.mark.slow
def test_acl_denies_by_default_and_allows_each_role_only_its_keys(material):
    m, _ = material
    f = f"magicmap/{m.fleet}"
    keys_ = {"own pose": f"{f}/robots/r1/pose", "other pose": f"{f}/robots/r2/pose",
             "own grid": f"{f}/robots/r1/submaps/3/grid",
             "other grid": f"{f}/robots/r2/submaps/3/grid",
             "match": f"{f}/robots/r2/constraints/match:r2:1:r1:4",
             "lockdown": f"{f}/master/lockdowns/r2/1",
             "operator": f"{f}/operator/constraints/op1",
             "switch": f"{f}/operator/switches/match:r2:1:r1:4",
             "outside": f"{f}x/robots/r1/pose"}
    # the GCS's link carries operator input too: its console (agent/web/) sends what the
    # operator identity signed (the envelope check, not the link, says who that is)
    allowed = {"r1": {"own pose", "own grid", "match"},
               "gcs": {"match", "lockdown", "operator", "switch"},
               "ops": {"match", "operator", "switch"}, "stranger": set()}
    query = f"{f}/agents/gcs/digest"
    for sender, want in allowed.items():
        ep = [f"tls/127.0.0.1:{_port()}"]
        # the sender runs without ACL of its own: a compromised host's config
        got = _exchange(_conf(ep, sec=_sec(m, "gcs")),
                        _conf(connect=ep, sec=_sec(m, sender, acl=False)), m.fleet,
                        list(keys_.values()), deletes=[keys_["own pose"]], query=query,
                        control=_conf(connect=ep, sec=_sec(m, "r1")))
        assert got["connected"], sender  # a fleet certificate: admitted, then filtered
        delivered = {name for name, k in keys_.items() if ("SampleKind.PUT", k) in got["puts"]}
        assert delivered == want, (sender, delivered, got)
        assert not any(kind == "SampleKind.DELETE" for kind, _ in got["puts"]), sender
        member = sender != "stranger"
        assert bool(got["queries"]) == member and bool(got["replies"]) == member, (sender, got)


@pytest.mark.slow
def test_acl_lets_only_an_agent_answer_for_itself(material):
    """A member declaring queryables for another agent's map/graph/digest is not asked."""
    m, _ = material
    f = f"magicmap/{m.fleet}"
    ep = [f"tls/127.0.0.1:{_port()}"]
    with zenoh.open(_conf(ep, sec=_sec(m, "gcs"))) as gcs:
        with zenoh.open(_conf(connect=ep, sec=_sec(m, "r1", acl=False))) as r1:
            for agent in ("r1", "r2"):
                k = f"{f}/agents/{agent}/graph"
                r1.declare_queryable(k, lambda q, k=k: q.reply(k, b"{}"))
            assert _wait(lambda: bool(list(gcs.info.peers_zid())))
            time.sleep(0.5)
            own = [r for r in gcs.get(f"{f}/agents/r1/graph", timeout=2.0) if r.ok is not None]
            other = [r for r in gcs.get(f"{f}/agents/r2/graph", timeout=2.0)
                     if r.ok is not None]
    assert own and not other, (len(own), len(other))


def test_acl_rules_cover_every_role_and_deny_by_default():
    acl = acl_rules("f", ROLES)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert names["members"] == sorted(ROLES) and names["masters"] == ["gcs"]
    assert names["operators"] == ["gcs", "ops"] and names["agent-r1"] == ["r1"]
    messages = {msg for r in acl["rules"] for msg in r["messages"]}
    assert {"put", "query", "reply"} <= messages and "delete" not in messages
    assert all(k.startswith("magicmap/f/") for r in acl["rules"] for k in r["key_exprs"])
    opts = SecureTransportOptions(mode="peer", listen=["tls/127.0.0.1:1"],
                                  multicast_scouting=False,
                                  security=ZenohSecurity(ca_cert="/c", cert="/a", key="/k",
                                                         fleet="f",
                                                         roles=tuple(ROLES.items())))
    conf = json.loads(opts.zenoh_config().get_json("transport/link/tls"))
    assert conf["enable_mtls"] is True and conf["verify_name_on_connect"] is True
    assert json.loads(opts.zenoh_config().get_json("access_control"))["rules"]


def test_reject_log_writes_one_line_per_interval_not_per_message(caplog):
    import logging

    now = [0.0]
    rl = RejectLog("r1", interval_s=10.0, time_fn=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="agent.rejects"):
        for i in range(10_000):
            now[0] = i * 0.003  # 10,000 rejects over 30 s
            rl.record("schema" if i % 3 else "msgpack", f"magicmap/f/robots/x{i}/pose")
        rl.flush()
    assert sum(rl.totals.values()) == 10_000
    assert rl.lines_logged == len(caplog.records) <= 4
    assert "e.g. magicmap/f/robots/x" in caplog.records[0].getMessage()
    rl.record("schema", "k")
    assert rl.tick() is None  # the interval has not passed
    now[0] += 11.0
    assert "schema=1" in rl.tick() and rl.tick() is None
    with pytest.raises(ValueError):
        RejectLog("r1", interval_s=0)


@pytest.mark.slow
def test_a_router_with_fleet_material_enforces_the_acl_on_its_clients(tmp_path):
    """Sites joined by a router: with its own certificate and the roster's ACL, the router
    relays a robot's own puts to the GCS behind it and drops the robot's puts on another
    robot's, the master's and the operator's keys; queries and replies cross it."""
    from agent.transport.router import RouterOptions

    fleet = "f" + uuid.uuid4().hex[:8]
    roles = {"gcs": "master", "r1": "robot", "r2": "robot", "rt": "router"}
    m = new_fleet_material(tmp_path / "keys", fleet, roles)
    port = _port()
    router = RouterOptions(id="rt", listen=[f"tcp/127.0.0.1:{port}"], material=m.root)
    ep = [f"tls/127.0.0.1:{port}"]

    def client(agent: str, acl: bool) -> zenoh.Config:
        c = _conf(connect=ep, sec=for_agent(m.root, agent, fleet, roles if acl else {}))
        c.insert_json5("mode", '"client"')
        return c

    f = f"magicmap/{fleet}"
    puts = {"own pose": f"{f}/robots/r1/pose", "other pose": f"{f}/robots/r2/pose",
            "lockdown": f"{f}/master/lockdowns/r2/1", "operator": f"{f}/operator/constraints/o",
            "match": f"{f}/robots/r2/constraints/match:r2:1:r1:4"}
    got: list[str] = []
    with zenoh.open(router.zenoh_config()) as _r:
        with zenoh.open(client("gcs", acl=True)) as gcs:
            gcs.declare_subscriber(f"{f}/**", lambda s: got.append(str(s.key_expr)))
            with zenoh.open(client("r1", acl=False)) as r1:  # a compromised robot's config
                qk = f"{f}/agents/r1/digest"
                r1.declare_queryable(qk, lambda q: q.reply(qk, b"d"))
                assert _wait(lambda: bool(list(r1.info.routers_zid())), 5.0)
                assert _wait(lambda: (r1.put(puts["own pose"], b"x"),
                                      puts["own pose"] in got)[1], 5.0), "nothing relayed"
                got.clear()
                for _ in range(2):
                    for k in puts.values():
                        r1.put(k, b"x")
                    time.sleep(0.2)
                replies = [r for r in gcs.get(qk, timeout=3.0) if r.ok is not None]
                time.sleep(0.5)
    delivered = {name for name, k in puts.items() if k in got}
    assert delivered == {"own pose", "match"}, (delivered, got)
    assert replies, "a query through the router got no reply"
