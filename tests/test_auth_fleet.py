"""A fleet rejects data from anyone not in it: Zenoh mTLS, user/password, ACL (real sessions on
loopback), and the per-fleet HMAC key with replay protection (unsigned, forged, replayed)."""

from __future__ import annotations

import json
import logging
import os
import socket
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from agent.rejects import RejectLog
from agent.security import FleetAuth, FleetKeyError, load_fleet_key, new_fleet_material
from agent.security.material import KeyMaterialError, openssl_path
from agent.security.zenoh_security import (
    SecureTransportOptions,
    ZenohSecurity,
    apply_security,
    for_agent,
)
from protocol import envelope, examples, keys
from protocol.errors import DecodeError

needs_openssl = pytest.mark.skipif(openssl_path() is None, reason="openssl CLI not installed")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _conf(listen=(), connect=(), sec: ZenohSecurity | None = None, agents=()) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    if sec is not None:
        apply_security(c, sec, agents)
    return c


def _wait(pred, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def _deliveries(listener_conf: zenoh.Config, sender_conf: zenoh.Config, fleet: str,
                keys_to_put: list[str], settle_s: float = 1.0,
                control_conf: zenoh.Config | None = None) -> tuple[list[str], bool]:
    """Keys the listener received when the sender put once on each of ``keys_to_put``, and
    whether the sender's session ever reached the listener.

    With ``control_conf`` (a member's config) a control sender first proves the listener is up
    and delivering, so an empty answer means refused, not never listening."""
    got: list[str] = []
    with zenoh.open(listener_conf) as a:
        sub = a.declare_subscriber(f"magicmap/{fleet}/**", lambda s: got.append(str(s.key_expr)))
        if control_conf is not None:
            control = f"magicmap/{fleet}/control"
            with zenoh.open(control_conf) as c:
                assert _wait(lambda: bool(list(c.info.peers_zid()))), "control never connected"
                assert _wait(lambda: (c.put(control, b"x"), control in got)[1]), \
                    "the listener delivered nothing from a member"
            got.clear()
        with zenoh.open(sender_conf) as b:
            probe = f"magicmap/{fleet}/probe"
            # wait (bounded) until a session exists, then put the keys under test
            connected = _wait(lambda: bool(list(b.info.peers_zid())), settle_s)
            for _ in range(3):
                for k in keys_to_put:
                    b.put(k, b"x")
                time.sleep(0.1)
            b.put(probe, b"x")
            _wait(lambda: probe in got, 0.6)
        sub.undeclare()
    return got, connected


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    if openssl_path() is None:
        pytest.skip("openssl CLI not installed")
    root = tmp_path_factory.mktemp("keys")
    fleet = "f" + uuid.uuid4().hex[:8]
    m = new_fleet_material(root / "fleet", fleet, ["gcs", "r1", "r2"])
    other = new_fleet_material(root / "other", "intruders", ["gcs", "r1"])
    return m, other


@needs_openssl
def test_keys_new_writes_private_files_and_refuses_to_overwrite(material, tmp_path):
    m, _ = material
    for rel in [m.fleet_key, m.ca_key, m.users, *m.keys.values(), *m.passwords.values()]:
        assert os.stat(m.path(rel)).st_mode & 0o077 == 0, rel
    key = load_fleet_key(m.path(m.fleet_key))
    assert len(key) == 32
    with pytest.raises(KeyMaterialError, match="refusing"):
        new_fleet_material(m.root, m.fleet, ["gcs"])
    # the certificate chains to the fleet CA and names the agent
    import subprocess

    out = subprocess.run(["openssl", "verify", "-CAfile", str(m.path(m.ca_cert)),
                          str(m.path(m.certs["r1"]))], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    bad = tmp_path / "k"
    bad.write_text("zz")
    bad.chmod(0o600)
    with pytest.raises(FleetKeyError, match="hex"):
        load_fleet_key(bad)
    bad.write_text("00" * 32)
    bad.chmod(0o644)
    with pytest.raises(FleetKeyError, match="readable by other"):
        load_fleet_key(bad)


@pytest.mark.slow
@needs_openssl
def test_mtls_admits_only_certificates_of_the_fleet_ca(material):
    m, other = material
    port = _port()
    listen = [f"tls/127.0.0.1:{port}"]
    k = f"magicmap/{m.fleet}/robots/r1/pose"
    gcs = for_agent(m, "gcs", usrpwd=False)
    member_conf = for_agent(m, "r1", usrpwd=False)
    member, connected = _deliveries(_conf(listen, sec=gcs), _conf(connect=listen,
                                    sec=member_conf), m.fleet, [k])
    assert connected and k in member
    # an outsider who trusts our CA but holds a certificate of another CA
    outsider = for_agent(other, "r1", usrpwd=False).model_copy(
        update={"ca_cert": m.path(m.ca_cert)})
    port2 = _port()
    listen2 = [f"tls/127.0.0.1:{port2}"]
    got, connected = _deliveries(_conf(listen2, sec=gcs), _conf(connect=listen2, sec=outsider),
                                 m.fleet, [k], control_conf=_conf(connect=listen2,
                                                                  sec=member_conf))
    assert got == [] and not connected
    # and one with no TLS at all cannot speak to a tls/ endpoint
    port3 = _port()
    listen3 = [f"tls/127.0.0.1:{port3}"]
    got, connected = _deliveries(_conf(listen3, sec=gcs),
                                 _conf(connect=[f"tcp/127.0.0.1:{port3}"]), m.fleet, [k],
                                 control_conf=_conf(connect=listen3, sec=member_conf))
    assert got == [] and not connected


@needs_openssl
def test_usrpwd_rejects_a_wrong_password_and_acl_keeps_robots_off_master_keys(material):
    m, _ = material
    port = _port()
    listen = [f"tcp/127.0.0.1:{port}"]
    agents = m.agents
    gcs = for_agent(m, "gcs", tls=False, masters=["gcs"])
    r1 = for_agent(m, "r1", tls=False)  # r1's own config without ACL: a compromised robot
    pose = f"magicmap/{m.fleet}/robots/r1/pose"
    lock = f"magicmap/{m.fleet}/master/lockdowns/r2/3"
    oper = f"magicmap/{m.fleet}/operator/constraints/op1"
    got, connected = _deliveries(_conf(listen, sec=gcs, agents=agents),
                                 _conf(connect=listen, sec=r1), m.fleet, [pose, lock, oper])
    assert connected and pose in got and lock not in got and oper not in got
    wrong = r1.model_copy(update={"password": "guess"})
    port2 = _port()
    listen2 = [f"tcp/127.0.0.1:{port2}"]
    got, connected = _deliveries(_conf(listen2, sec=gcs, agents=agents),
                                 _conf(connect=listen2, sec=wrong), m.fleet, [pose],
                                 control_conf=_conf(connect=listen2, sec=r1))
    assert got == [] and not connected


@needs_openssl
def test_secure_transport_options_carry_the_settings_into_the_transport(material):
    m, _ = material
    opts = SecureTransportOptions(mode="peer", listen=["tls/127.0.0.1:1"],
                                  multicast_scouting=False,
                                  security=for_agent(m, "gcs", masters=["gcs"]),
                                  acl_agents=tuple(m.agents))
    conf = json.loads(opts.zenoh_config().get_json("transport/link/tls"))
    assert conf["enable_mtls"] is True and conf["root_ca_certificate"].endswith("ca.pem")
    acl = json.loads(opts.zenoh_config().get_json("access_control"))
    assert acl["subjects"][0]["usernames"] == ["r1", "r2"]


def test_fleet_key_drops_unsigned_forged_and_replayed_envelopes(caplog):
    fleet = "f" + uuid.uuid4().hex[:8]
    key, other_key = os.urandom(32), os.urandom(32)
    ours, theirs = FleetAuth(key), FleetAuth(other_key)
    receiver = FleetAuth(key)
    msgs = examples.example_keyed(fleet)
    rejects = RejectLog("gcs", interval_s=3600.0)
    accepted = 0
    sent: list[tuple[str, bytes]] = []
    for i, (k, msg) in enumerate(msgs):
        good = ours.seal(msg, "r1", seq=i + 1, stamp=float(i))
        sent.append((k, good))
        for data in (good,
                     envelope.encode(msg, "r1", seq=i + 1000, stamp=0.0),      # unsigned
                     theirs.seal(msg, "r1", seq=i + 2000, stamp=0.0),          # other fleet
                     good[:-1] + bytes([good[-1] ^ 1]),                         # tampered tag
                     good):                                                     # replayed
            try:
                receiver.open(data, k)
                accepted += 1
            except DecodeError as err:
                rejects.record_error(k, err)
    n = len(msgs)
    assert accepted == n
    assert rejects.totals == {"unsigned": n, "signature": 2 * n, "replay": n}
    # a resync reply re-delivers an old envelope on purpose: verified, not replay-checked
    k0, d0 = sent[0]
    assert receiver.open(d0, k0, live=False).signed
    with caplog.at_level(logging.WARNING, logger="agent.rejects"):
        line = rejects.flush()
    assert line is not None and "replay=" in line and rejects.lines_logged == 1
    assert sum("rejected" in r.getMessage() for r in caplog.records) == 1


def test_reject_log_writes_one_line_per_interval_not_per_message(caplog):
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


def test_fleet_key_file_must_exist(tmp_path: Path):
    with pytest.raises(FleetKeyError, match="cannot read"):
        load_fleet_key(tmp_path / "none")
    assert keys.fleet_prefix("f") == "magicmap/f/"


@needs_openssl
def test_keys_new_command_line(tmp_path, capsys):
    from agent.cli import main

    out = tmp_path / "k"
    assert main(["keys", "new", "--out", str(out), "--fleet", "f1", "--agent", "gcs",
                 "--agent", "r1", "--san", "IP:10.213.7.2"]) == 0
    assert "fleet f1: material for gcs, r1" in capsys.readouterr().out
    assert main(["keys", "new", "--out", str(out), "--agent", "gcs"]) == 2
    assert "refusing" in capsys.readouterr().err
    assert main(["keys", "new", "--out", str(tmp_path / "x"), "--san", "bogus"]) == 2
    assert main(["keys", "show", str(out)]) == 0
    assert "agents/r1.key" in capsys.readouterr().out
