"""Identities without a network: `magicmap keys` material (through `cryptography`, no openssl
CLI), the signed roster (bounded, verified on load, versioned updates), the authorisation
table, and envelopes signed by their sender and opened against the roster."""

from __future__ import annotations

import json
import os

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from agent.security.material import (
    KeyMaterialError,
    load_ca_certificate,
    load_ca_public,
    load_fleet_roster,
    load_signer,
    new_fleet_material,
    update_fleet,
)
from agent.security.policy import authorise
from agent.security.roster import (
    MAX_ROSTER_BYTES,
    Member,
    Roster,
    RosterError,
    accept_update,
    parse_roster,
    sign_roster,
)
from agent.security.runtime import AgentSecurity, SecurityError
from agent.security.signing import FleetGate
from protocol import envelope, examples, keys
from protocol.errors import DecodeError
from protocol.messages import Constraint, Lockdown

ROLES = {"gcs": "master", "g2": "gcs", "r1": "robot", "r2": "robot", "ops": "operator"}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    return new_fleet_material(tmp_path_factory.mktemp("keys") / "f", "f", ROLES)


def signers(m):
    return {a: load_signer(m.signing_key(a), a) for a in m.agents}


def test_keys_new_writes_a_ca_certificates_named_by_agent_and_a_signed_roster(fleet, tmp_path):
    m = fleet
    for rel in [m.ca_key, *(f"agents/{a}.{x}" for a in m.agents for x in ("key", "sign"))]:
        assert os.stat(m.path(rel)).st_mode & 0o077 == 0, rel
    ca = load_ca_certificate(m.path(m.ca_cert))
    for a in m.agents:
        cert = x509.load_pem_x509_certificate(m.cert(a).read_bytes())
        cert.verify_directly_issued_by(ca)  # chains to the fleet CA (raises if not)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == a
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert a in san.get_values_for_type(x509.DNSName)
    roster = load_fleet_roster(m.root)
    assert roster.version == 1 and {a: roster.role(a) for a in m.agents} == ROLES
    for a, s in signers(m).items():
        assert roster.member(a).key == s.public
    with pytest.raises(KeyMaterialError, match="refusing"):
        new_fleet_material(m.root, "f", {"gcs": "master"})
    with pytest.raises(ValueError, match="role"):
        new_fleet_material(tmp_path / "x", "f", {"r1": "boss"})
    with pytest.raises(ValueError, match="SAN"):
        new_fleet_material(tmp_path / "y", "f", {"r1": "robot"}, sans=["bogus"])


def _doc(m) -> dict:
    return json.loads(m.path(m.roster).read_bytes())


def test_a_roster_is_verified_on_load_with_a_clear_error(fleet):
    m = fleet
    ca = load_ca_public(m.path(m.ca_cert))
    good = m.path(m.roster).read_bytes()
    assert parse_roster(good, ca).fleet == "f"
    tampered = _doc(m)
    tampered["agents"][0]["role"] = "master"
    other_ca = ec.generate_private_key(ec.SECP256R1())
    cases = {
        "signature does not verify": json.dumps(tampered).encode(),
        "not JSON": b"{" * 10,
        "format must be": json.dumps({"format": "x"}).encode(),
        "schema 9": json.dumps({**_doc(m), "schema": 9}).encode(),
        "1 to": b"x" * (MAX_ROSTER_BYTES + 1),
        "fields must be": json.dumps({**_doc(m), "extra": 1}).encode(),
    }
    for why, data in cases.items():
        with pytest.raises(RosterError, match=why):
            parse_roster(data, ca)
    with pytest.raises(RosterError, match="signature"):
        parse_roster(good, other_ca.public_key())
    # a roster the CA signed can still be malformed: every field is checked
    r = Roster("f", 2, 0.0, {"r1": Member("r1", "robot", b"\0" * 32)})
    doc = json.loads(sign_roster(r, other_ca))
    doc["agents"].append(doc["agents"][0])
    with pytest.raises(RosterError, match="listed twice"):
        parse_roster(_resign(doc, other_ca), other_ca.public_key())
    doc["agents"] = [{**doc["agents"][0], "key": "zz" * 32}]
    with pytest.raises(RosterError, match="Ed25519"):
        parse_roster(_resign(doc, other_ca), other_ca.public_key())
    doc["agents"] = [{**doc["agents"][0], "key": "00" * 32, "id": "a/b"}]
    with pytest.raises(RosterError, match="agent id"):
        parse_roster(_resign(doc, other_ca), other_ca.public_key())


def _resign(doc: dict, ca) -> bytes:
    from cryptography.hazmat.primitives import hashes

    from agent.security.roster import canonical_bytes

    doc = {k: v for k, v in doc.items() if k != "signature"}
    doc["signature"] = ca.sign(canonical_bytes(doc), ec.ECDSA(hashes.SHA256())).hex()
    return json.dumps(doc).encode()


def test_only_a_newer_roster_of_the_same_fleet_replaces_the_current_one(fleet):
    r = load_fleet_roster(fleet.root)
    newer = r.with_members(r.members.values())
    assert accept_update(r, newer).version == r.version + 1
    with pytest.raises(RosterError, match="not above"):
        accept_update(newer, r)
    with pytest.raises(RosterError, match="fleet"):
        accept_update(r, Roster("g", 9, 0.0, {}))


def test_authorisation_table():
    f = "f"
    ex = {keys.parse(k).kind: (keys.parse(k), m) for k, m in examples.example_keyed(f)}
    K = keys.Kind
    m_key, m_body = ex[K.SUBMAP_META]
    assert authorise("robot", m_key.robot, m_key, m_body) is None
    assert "may not publish" in authorise("robot", "r9", m_key, m_body)
    assert "may not publish" in authorise("master", m_key.robot, m_key, m_body)
    l_key, l_body = ex[K.LOCKDOWN]
    assert authorise("master", "gcs", l_key, l_body) is None
    assert "not a master" in authorise("robot", "r1", l_key, l_body)
    assert "not a master" in authorise("gcs", "g2", l_key, l_body)
    o_key, o_body = ex[K.OPERATOR_CONSTRAINT]
    assert authorise("operator", o_body.origin, o_key, o_body) is None
    # operator input only from an operator identity: the GCS's console signs as one, never as
    # the GCS (a master may lock submaps down, not speak for the operator)
    assert "not an operator" in authorise("master", "gcs", o_key, o_body)
    assert "not an operator" in authorise("robot", "r1", o_key, o_body)
    assert "not an operator" in authorise("gcs", "g2", o_key, o_body)
    s_key, s_body = ex[K.OPERATOR_SWITCH]
    assert authorise("operator", "ops", s_key, s_body) is None
    assert "not an operator" in authorise("master", "gcs", s_key, s_body)
    assert "not an operator" in authorise("robot", "r2", s_key, s_body)
    info = ((25.0, 0, 0), (0, 25.0, 0), (0, 0, 100.0))
    match = Constraint(id="match:r1:1:r2:2", kind="match", frm=("r1", 1), to=("r2", 2),
                       z=(1.0, 0.0, 0.0), information=info, stamp=1.0, origin="r2")
    mk = keys.parse(envelope.key_for(f, match))
    assert authorise("robot", "r2", mk, match) is None  # under r1's key, from r2: allowed
    assert authorise("gcs", "g2", mk, match.model_copy(update={"origin": "g2"})) is None
    assert "made by" in authorise("robot", "r3", mk, match)  # claims to be r2's
    gps = Constraint(id="gps:r1:1", kind="gps", frm=("r1", 1), z=(1.0, 0.0, 0.0),
                     information=info, stamp=1.0, origin="r2")
    gk = keys.parse(envelope.key_for(f, gps))
    assert "may not publish" in authorise("robot", "r2", gk, gps)
    d_key, d_body = ex[K.AGENT_DIGEST]
    assert authorise("robot", d_key.agent, d_key, d_body) is None
    assert "answer for" in authorise("robot", "r9", d_key, d_body)
    assert "nobody" in authorise("master", "gcs", keys.parse("magicmap/f/agents/gcs/map"),
                                 l_body)
    assert isinstance(l_body, Lockdown)


def test_the_gate_admits_only_what_the_roster_and_the_policy_allow(fleet):
    m = fleet
    s = signers(m)
    gate = FleetGate(load_fleet_roster(m.root))
    seq = iter(range(1, 10_000))
    outsider = load_signer(new_fleet_material(m.root.parent / "o", "f", {"r1": "robot"})
                           .signing_key("r1"), "r1")
    for k, msg in examples.example_keyed("f"):
        sender = {keys.Kind.LOCKDOWN: "gcs", keys.Kind.OPERATOR_CONSTRAINT: "ops",
                  keys.Kind.OPERATOR_SWITCH: "ops",
                  keys.Kind.AGENT_DIGEST: keys.parse(k).agent}.get(keys.parse(k).kind)
        sender = sender or (msg.origin if isinstance(msg, Constraint) else keys.parse(k).robot)
        good = envelope.encode(msg, sender, next(seq), 1.0, signer=s[sender])
        assert gate.open(good, k, "live").signed
        with pytest.raises(DecodeError) as e:
            gate.open(good, k, "live")
        assert e.value.reason == "replay"
        assert gate.open(good, k, "resync").sender == sender  # resync re-delivers: fine
        bad = {
            "unsigned": envelope.encode(msg, sender, next(seq), 1.0),
            "unknown-sender": envelope.encode(msg, "r7", next(seq), 1.0, signer=s["r1"]),
            "signature": envelope.encode(msg, sender, next(seq), 1.0, signer=outsider),
        }
        forger = "r2" if sender != "r2" else "r1"
        bad["unauthorised"] = envelope.encode(msg, forger, next(seq), 1.0, signer=s[forger])
        if sender != forger:  # someone else's key under the sender's name
            bad["signature "] = envelope.encode(msg, sender, next(seq), 1.0, signer=s[forger])
        for reason, data in bad.items():
            for source in ("live", "resync"):
                with pytest.raises(DecodeError) as e:
                    gate.open(data, k, source)
                assert e.value.reason == reason.strip(), (k, reason, source, e.value)


def test_revocation_and_rotation_take_effect_on_the_next_envelope(tmp_path):
    m = new_fleet_material(tmp_path / "k", "f", ROLES)
    old = signers(m)
    gate = FleetGate(load_fleet_roster(m.root))
    k, pose = next((k, b) for k, b in examples.example_keyed("f")
                   if keys.parse(k).kind is keys.Kind.ROBOT_POSE)
    robot = keys.parse(k).robot
    before = envelope.encode(pose, robot, 1, 1.0, signer=old[robot])
    gate.open(before, k)
    update_fleet(m.root, rotate=[robot])
    gate.update(load_fleet_roster(m.root))
    new = load_signer(m.signing_key(robot), robot)
    assert new.public != old[robot].public
    gate.open(envelope.encode(pose, robot, 2, 1.0, signer=new), k)
    with pytest.raises(DecodeError, match="signature"):  # the retired key: not live
        gate.open(envelope.encode(pose, robot, 3, 1.0, signer=old[robot]), k)
    assert gate.open(before, k, "stored").sender == robot  # what was stored still verifies
    r = update_fleet(m.root, revoke=[robot])
    assert r.version == 3 and robot not in r.active()
    gate.update(load_fleet_roster(m.root))
    for source in ("live", "resync"):
        with pytest.raises(DecodeError) as e:
            gate.open(envelope.encode(pose, robot, 9, 1.0, signer=new), k, source)
        assert e.value.reason == "revoked"
    assert gate.open(before, k, "stored").sender == robot  # earlier items stay
    with pytest.raises(RosterError, match="not above"):  # the old roster cannot undo it
        gate.update(r.with_members(r.members.values(), version=2))


def test_an_agent_without_material_refuses_to_start_unless_insecure(fleet, tmp_path):
    from agent.config import SecurityConfig

    with pytest.raises(SecurityError, match="magicmap keys new"):
        AgentSecurity(SecurityConfig(), "r1", "f", "robot")
    with pytest.raises(SecurityError, match="roster.json"):
        AgentSecurity(SecurityConfig(material=tmp_path), "r1", "f", "robot")
    insecure = AgentSecurity(SecurityConfig(insecure=True), "r1", "f", "robot",
                             time_fn=lambda: 0.0)
    assert insecure.signer is None and insecure.warn_insecure() and not insecure.warn_insecure()
    ok = AgentSecurity(SecurityConfig(material=fleet.root), "r1", "f", "robot")
    assert ok.signer.public == ok.roster.member("r1").key
    for agent, role, master, why in [("r1", "gcs", False, "roster gives it role"),
                                     ("g2", "gcs", True, "roster gives it role"),
                                     ("r9", "robot", False, "not in"),
                                     ("r1", "robot", False, "fleet")]:
        with pytest.raises(SecurityError, match=why):
            AgentSecurity(SecurityConfig(material=fleet.root), agent,
                          "g" if why == "fleet" else "f", role, master)


def test_an_agent_picks_up_a_roster_update_and_its_rotated_key_without_restart(tmp_path):
    from agent.config import SecurityConfig

    m = new_fleet_material(tmp_path / "k", "f", ROLES)
    sec = AgentSecurity(SecurityConfig(material=m.root), "r1", "f", "robot",
                        time_fn=lambda: 0.0)
    assert sec.poll(force=True) is None  # unchanged
    first = sec.signer.public
    update_fleet(m.root, rotate=["r1"], revoke=["r2"])
    line = sec.poll(force=True)
    assert "version 2" in line and "'r2'" in line and "rotated" in line
    assert sec.signer.public != first and sec.signer.public == sec.roster.member("r1").key
    (m.root / "roster.json").write_text("{}")
    assert "not updated" in sec.poll(force=True) and sec.roster.version == 2


def test_keys_command_line(tmp_path, capsys):
    from agent.cli import main

    out = tmp_path / "k"
    assert main(["keys", "new", "--out", str(out), "--fleet", "f1", "--master", "gcs",
                 "--robot", "r1", "--agent", "ops:operator", "--san", "IP:10.213.7.2"]) == 0
    assert "gcs (master), r1 (robot), ops (operator)" in capsys.readouterr().out.replace(
        "r1 (robot), gcs (master)", "gcs (master), r1 (robot)")
    assert main(["keys", "new", "--out", str(out), "--master", "gcs"]) == 2
    assert "refusing" in capsys.readouterr().err
    assert main(["keys", "new", "--out", str(tmp_path / "x"), "--san", "bogus"]) == 2
    assert main(["keys", "add", str(out), "--robot", "r2"]) == 0
    assert main(["keys", "rotate", str(out), "--agent", "r1"]) == 0
    assert main(["keys", "revoke", str(out), "--agent", "r2"]) == 0
    assert "version 4" in capsys.readouterr().out
    assert main(["keys", "revoke", str(out), "--agent", "nobody"]) == 2
    assert main(["keys", "show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "REVOKED" in shown and "agents/r1.sign" in shown and "roster version 4" in shown


def test_magicmap_agent_refuses_to_start_without_material(tmp_path, capsys):
    from agent.cli import main
    from agent.config import dump_config, parse_config

    raw = {"fleet": {"name": "f"}, "agent": {"id": "gcs", "role": "gcs"},
           "store": {"path": str(tmp_path / "gcs.sqlite")}}
    p = tmp_path / "gcs.toml"
    p.write_text(dump_config(parse_config(raw)))
    assert main(["agent", "--config", str(p), "--check"]) == 2
    err = capsys.readouterr().err
    assert "no fleet material" in err and "magicmap keys new" in err
    assert "insecure = true" in err
    raw["security"] = {"insecure": True}
    p.write_text(dump_config(parse_config(raw)))
    assert main(["agent", "--config", str(p), "--check"]) == 0


def test_no_mutation_of_a_signed_envelope_opens_as_anything_else(fleet):
    """Every byte of every kind's signed envelope flipped (and every truncation): the gate
    refuses it with a known reason, or it is the same envelope (a flip msgpack ignores)."""
    from protocol.errors import REASONS

    s = signers(fleet)
    gate = FleetGate(load_fleet_roster(fleet.root))
    for k, msg in examples.example_keyed("f"):
        p = keys.parse(k)
        sender = {keys.Kind.LOCKDOWN: "gcs", keys.Kind.OPERATOR_CONSTRAINT: "ops",
                  keys.Kind.OPERATOR_SWITCH: "ops", keys.Kind.AGENT_DIGEST: p.agent}.get(p.kind)
        sender = sender or (msg.origin if isinstance(msg, Constraint) else p.robot)
        data = envelope.encode(msg, sender, 7, 1.0, signer=s[sender])
        good = gate.open(data, k, "resync")
        step = max(1, len(data) // 300)  # a grid is long: every step-th byte
        cases = [data[:cut] for cut in range(0, len(data), step)]
        for i in range(0, len(data), step):
            buf = bytearray(data)
            buf[i] ^= 0x01 << (i % 8)
            cases.append(bytes(buf))
        for case in cases:
            try:
                env = gate.open(case, k, "resync")
            except DecodeError as err:
                assert err.reason in REASONS and err.reason != "internal", err
                continue
            assert (env.sender, env.seq, env.body) == (good.sender, good.seq, good.body)


def test_every_message_kind_names_a_publisher_rule():
    from agent.security.policy import RULES
    from protocol import registry

    for row in registry.ROWS:
        assert row.publisher is None or row.publisher in RULES, row.kind
        # every kind that carries a message says who may publish it; the rest nobody
        assert (row.publisher is not None) == (row.model is not None), row.kind
