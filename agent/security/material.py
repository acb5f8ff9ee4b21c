"""Making and changing a fleet's identities (``magicmap keys``), with the ``cryptography`` package.

``new_fleet_material(out, fleet, {"gcs": "master", "r1": "robot", "ops": "operator"})`` writes::

    ca.pem, ca.key          the fleet CA (ECDSA P-256): issues the TLS certificates and signs
                            the roster. ca.key stays with the operator, never on a robot.
    roster.json             who is in the fleet: id, role, Ed25519 public key (signed by the CA)
    agents/<id>.pem, .key   the agent's TLS certificate (subject CN = the agent id, DNS SAN the
                            id, plus localhost / 127.0.0.1 and --san) and its ECDSA key: Zenoh
                            mutual TLS, checked by name, and the ACL's subject
    agents/<id>.sign        the agent's Ed25519 key: it signs every envelope the agent sends
    manifest.json           what is where (no secrets)

:func:`update_fleet` makes a new roster version: ``revoke`` agents, ``rotate`` their signing
keys (the old public key is kept as retired, so what they stored before still verifies), or
``add`` new ones. Private files are mode 0600 and written atomically; nothing here calls a
command-line tool.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import json
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent.security.roster import ROLES, Member, Roster, RosterError, load_roster, sign_roster
from agent.security.signing import Signer
from protocol import keys

_SAN = re.compile(r"^(DNS:[A-Za-z0-9.\-*]{1,253}|IP:[0-9a-fA-F:.]{2,45})$")
MAX_PRIVATE_KEY_BYTES = 16 * 1024


class KeyMaterialError(RuntimeError):
    """Material could not be made or read (a file in the way, missing, unreadable, mismatched)."""


@dataclass
class FleetMaterial:
    """Where everything is (paths relative to ``root``) and the CA's fingerprint."""

    root: Path
    fleet: str
    roles: dict[str, str]
    ca_cert: str = "ca.pem"
    ca_key: str = "ca.key"
    roster: str = "roster.json"
    ca_sha256: str = ""
    created: float = 0.0
    files: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def agents(self) -> list[str]:
        return list(self.roles)

    def manifest(self) -> dict:
        d = asdict(self)
        d["root"] = str(self.root)
        return d

    def path(self, rel: str) -> Path:
        return self.root / rel

    def cert(self, agent: str) -> Path:
        return self.root / f"agents/{agent}.pem"

    def tls_key(self, agent: str) -> Path:
        return self.root / f"agents/{agent}.key"

    def signing_key(self, agent: str) -> Path:
        return self.root / f"agents/{agent}.sign"


# --- files --------------------------------------------------------------------------------


def _write(path: Path, data: bytes, private: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _pem_private(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _read_private(path: Path, what: str):
    try:
        st = path.stat()
        if st.st_size > MAX_PRIVATE_KEY_BYTES:
            raise KeyMaterialError(f"{path}: {what} is {st.st_size} bytes: not a key file")
        data = path.read_bytes()
    except OSError as err:
        raise KeyMaterialError(f"{path}: cannot read {what}: {err.strerror or err}") from None
    if st.st_mode & 0o077:
        raise KeyMaterialError(f"{path}: {what} is readable by other users (mode "
                               f"{st.st_mode & 0o777:o}); chmod 600 it")
    try:
        return serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:
        raise KeyMaterialError(f"{path}: not a PEM private key ({err})") from None


def load_ca_certificate(path: str | Path) -> x509.Certificate:
    p = Path(path)
    try:
        return x509.load_pem_x509_certificate(p.read_bytes())
    except OSError as err:
        raise KeyMaterialError(f"{p}: cannot read the fleet CA: {err.strerror or err}") from None
    except ValueError as err:
        raise KeyMaterialError(f"{p}: not a PEM certificate ({err})") from None


def load_ca_public(path: str | Path) -> ec.EllipticCurvePublicKey:
    """The CA's public key (what verifies a roster), from ``ca.pem``."""
    pub = load_ca_certificate(path).public_key()
    if not isinstance(pub, ec.EllipticCurvePublicKey):
        raise KeyMaterialError(f"{path}: the fleet CA must have an EC key")
    return pub


def load_signer(path: str | Path, agent: str) -> Signer:
    """Agent ``agent``'s envelope signer from its ``agents/<id>.sign`` file (mode 0600)."""
    key = _read_private(Path(path), "signing key")
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyMaterialError(f"{path}: not an Ed25519 key")
    return Signer(agent, key)


# --- certificates ---------------------------------------------------------------------------


def _name(cn: str, org: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, org),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _ca(fleet: str, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"magicmap fleet {fleet} CA", "magicmap")
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _sans(agent: str, extra: Sequence[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = [x509.DNSName(agent), x509.DNSName("localhost"),
                                   x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for s in extra:
        kind, _, value = s.partition(":")
        out.append(x509.DNSName(value) if kind == "DNS"
                   else x509.IPAddress(ipaddress.ip_address(value)))
    return out


def issue_certificate(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
                      agent: str, fleet: str, sans: Sequence[str] = (), days: int = 825
                      ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A TLS key and certificate for ``agent``: subject CN = the id (Zenoh's ACL subject and
    what ``verify_name_on_connect`` checks via the DNS SAN), for server and client auth."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(agent, f"magicmap {fleet}"))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=True,
                                         content_commitment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(_sans(agent, sans)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


# --- making and updating a fleet -------------------------------------------------------------


def _check_roles(roles: Mapping[str, str]) -> dict[str, str]:
    out = {}
    for a, r in roles.items():
        try:
            keys.check_name(a, "agent id")
        except keys.InvalidKey as err:
            raise ValueError(str(err)) from None
        if r not in ROLES:
            raise ValueError(f"agent {a!r}: role {r!r} is not one of {', '.join(ROLES)}")
        out[a] = r
    return out


def _issue_agent(m: FleetMaterial, ca_key, ca_cert, agent: str, sans: Sequence[str],
                 days: int) -> bytes:
    """Write agent's TLS key + certificate and signing key; returns its public signing key."""
    tls_key, cert = issue_certificate(ca_key, ca_cert, agent, m.fleet, sans, days)
    _write(m.tls_key(agent), _pem_private(tls_key), private=True)
    _write(m.cert(agent), cert.public_bytes(serialization.Encoding.PEM), private=False)
    return _new_signing_key(m, agent)


def _new_signing_key(m: FleetMaterial, agent: str) -> bytes:
    sk = Ed25519PrivateKey.generate()
    _write(m.signing_key(agent), _pem_private(sk), private=True)
    m.files[agent] = {"cert": f"agents/{agent}.pem", "tls_key": f"agents/{agent}.key",
                      "signing_key": f"agents/{agent}.sign"}
    return Signer(agent, sk).public


def new_fleet_material(out: Path, fleet: str, roles: Mapping[str, str],
                       sans: Sequence[str] = (), days: int = 825,
                       overwrite: bool = False) -> FleetMaterial:
    """Write a CA, roster (version 1) and each agent's certificate and keys into ``out``.

    Refuses to overwrite existing material unless ``overwrite`` (a new CA locks every host
    holding the old one out). Raises ``ValueError`` for a bad name, role, SAN or day count,
    :class:`KeyMaterialError` when a file is in the way."""
    out = Path(out)
    try:
        keys.check_name(fleet, "fleet name")
    except keys.InvalidKey as err:
        raise ValueError(str(err)) from None
    roles = _check_roles(roles)
    if not roles:
        raise ValueError("name at least one agent (--master gcs --robot r1 ...)")
    for s in sans:
        if not _SAN.match(s):
            raise ValueError(f"SAN {s!r} must look like DNS:host.example or IP:10.0.0.5")
        if s.startswith("IP:"):
            try:
                ipaddress.ip_address(s[3:])
            except ValueError:
                raise ValueError(f"SAN {s!r}: not an IP address") from None
    if not 1 <= days <= 36500:
        raise ValueError(f"days must be 1..36500, got {days}")
    if (out / "ca.key").exists() and not overwrite:
        raise KeyMaterialError(f"{out / 'ca.key'} exists: refusing to replace a fleet's CA "
                               "(pass --force to make a new fleet; every host then needs it)")
    m = FleetMaterial(root=out.resolve(), fleet=fleet, roles=roles, created=time.time())
    ca_key, ca_cert = _ca(fleet, days)
    _write(out / m.ca_key, _pem_private(ca_key), private=True)
    _write(out / m.ca_cert, ca_cert.public_bytes(serialization.Encoding.PEM), private=False)
    m.ca_sha256 = hashlib.sha256(ca_cert.public_bytes(serialization.Encoding.DER)).hexdigest()
    members = [Member(id=a, role=r, key=_issue_agent(m, ca_key, ca_cert, a, sans, days))
               for a, r in roles.items()]
    roster = Roster(fleet=fleet, version=1, issued=time.time(),
                    members={x.id: x for x in members})
    _write(out / m.roster, sign_roster(roster, ca_key), private=False)
    _write(out / "manifest.json", (json.dumps(m.manifest(), indent=2) + "\n").encode(), False)
    return m


def load_manifest(root: Path) -> FleetMaterial:
    """Read back what :func:`new_fleet_material` wrote (``manifest.json`` in ``root``)."""
    root = Path(root)
    try:
        d = json.loads((root / "manifest.json").read_text())
        d["root"] = root.resolve()
        return FleetMaterial(**d)
    except (OSError, ValueError, TypeError) as err:
        raise KeyMaterialError(f"{root}: no readable manifest.json ({err})") from None


def load_fleet_roster(root: Path) -> Roster:
    m = load_manifest(root)
    return load_roster(m.path(m.roster), load_ca_public(m.path(m.ca_cert)))


def update_fleet(root: Path, revoke: Sequence[str] = (), rotate: Sequence[str] = (),
                 add: Mapping[str, str] | None = None, sans: Sequence[str] = (),
                 days: int = 825) -> Roster:
    """Sign the next roster version in ``root`` (needs ``ca.key``): ``revoke`` agents, give
    ``rotate`` agents new signing keys (old public key kept as retired), ``add`` new agents
    with certificates and keys. Copy ``roster.json`` (and a rotated agent's ``.sign``) to the
    hosts: agents pick both up without a restart. Raises ValueError / KeyMaterialError."""
    m = load_manifest(root)
    ca_key = _read_private(m.path(m.ca_key), "CA key")
    ca_cert = load_ca_certificate(m.path(m.ca_cert))
    try:
        current = load_roster(m.path(m.roster), ca_key.public_key())
    except RosterError as err:
        raise KeyMaterialError(str(err)) from None
    members = dict(current.members)
    add = _check_roles(add or {})
    for a in [*revoke, *rotate]:
        if a not in members:
            raise ValueError(f"{a!r} is not in the roster (has {sorted(members)})")
    for a in add:
        if a in members:
            raise ValueError(f"{a!r} is already in the roster (rotate it instead)")
    for a in revoke:
        members[a] = Member(a, members[a].role, members[a].key, members[a].retired, True)
    for a in rotate:
        old = members[a]
        if old.revoked:
            raise ValueError(f"{a!r} is revoked: add a new agent id instead")
        retired = (old.key, *old.retired)[:8]
        members[a] = Member(a, old.role, _new_signing_key(m, a), retired)
    for a, r in add.items():
        members[a] = Member(a, r, _issue_agent(m, ca_key, ca_cert, a, sans, days))
        m.roles[a] = r
    new = current.with_members(members.values(), issued=time.time())
    _write(m.path(m.roster), sign_roster(new, ca_key), private=False)
    _write(m.path("manifest.json"), (json.dumps(m.manifest(), indent=2) + "\n").encode(), False)
    return new


__all__ = ["FleetMaterial", "KeyMaterialError", "issue_certificate", "load_ca_certificate",
           "load_ca_public", "load_fleet_roster", "load_manifest", "load_signer",
           "new_fleet_material", "update_fleet"]
