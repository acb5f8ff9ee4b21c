"""Making a fleet's secrets: the HMAC fleet key, a private CA, and per-agent TLS certificates.

``magicmap keys new --out DIR --fleet F --agent gcs --agent r1 ...`` calls
:func:`new_fleet_material`.
Why these pieces:

* ``fleet.key`` - 32 random bytes (hex), the application-level key every envelope is signed
  with (``protocol.envelope``, HMAC-SHA256). It is what keeps an outsider's data out of the map
  even where the network itself is open (a shared radio channel, a misconfigured router).
* ``ca.pem`` / ``ca.key`` - a private certificate authority for the fleet. Zenoh's TLS links
  with client certificates (mTLS) admit a peer only if its certificate chains to this CA, so a
  host without a certificate cannot even open a session. Keep ``ca.key`` off the robots: it is
  needed only to issue certificates for new hosts.
* ``agents/<id>.pem`` + ``agents/<id>.key`` - one certificate per host (ECDSA P-256; CN and a
  DNS SAN are the agent id, plus the SANs given, e.g. its IP), used both to listen and to connect.
* ``users.txt`` + ``agents/<id>.password`` - Zenoh user/password authentication (``usrpwd``):
  a second, independent gate, and what the access-control rules name agents by.

Private files are written with mode 0600. The ``openssl`` command-line tool does the
certificate work (Python's standard library cannot issue certificates); the random numbers come
from :mod:`secrets`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

FLEET_KEY_BYTES = 32
_NAME = re.compile(r"^[A-Za-z0-9_\-.:]{1,64}$")
_SAN = re.compile(r"^(DNS:[A-Za-z0-9.\-*]{1,253}|IP:[0-9a-fA-F:.]{2,45})$")


class KeyMaterialError(RuntimeError):
    """Material could not be made (no openssl, a file in the way, openssl failed)."""


@dataclass
class FleetMaterial:
    """Where everything was written (paths relative to ``root``) and the CA's fingerprint."""

    root: Path
    fleet: str
    agents: list[str]
    fleet_key: str = "fleet.key"
    ca_cert: str = "ca.pem"
    ca_key: str = "ca.key"
    users: str = "users.txt"
    certs: dict[str, str] = field(default_factory=dict)
    keys: dict[str, str] = field(default_factory=dict)
    passwords: dict[str, str] = field(default_factory=dict)
    ca_sha256: str = ""
    created: float = 0.0

    def manifest(self) -> dict:
        d = asdict(self)
        d["root"] = str(self.root)
        return d

    def path(self, rel: str) -> Path:
        return self.root / rel


def openssl_path() -> str | None:
    return shutil.which("openssl")


def _openssl(args: Sequence[str], cwd: Path) -> None:
    exe = openssl_path()
    if exe is None:
        raise KeyMaterialError("the `openssl` command is not installed (Debian: apt-get install "
                               "openssl); it issues the fleet's TLS certificates")
    try:
        res = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired as err:
        raise KeyMaterialError(f"openssl {args[0]} timed out") from err
    if res.returncode != 0:
        raise KeyMaterialError(f"openssl {' '.join(args[:2])} failed: {res.stderr.strip()[:400]}")


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def _fingerprint(pem_path: Path) -> str:
    import ssl

    der = ssl.PEM_cert_to_DER_cert(pem_path.read_text())
    return hashlib.sha256(der).hexdigest()


def new_fleet_material(out: Path, fleet: str, agents: Sequence[str],
                       sans: Sequence[str] = (), days: int = 825,
                       overwrite: bool = False) -> FleetMaterial:
    """Write a fleet key, CA, and a certificate + password for each agent into ``out``.

    Refuses to overwrite existing material unless ``overwrite`` (replacing a fleet key locks every
    host holding the old one out, so it must be deliberate). Raises ``ValueError`` for a bad
    name, SAN or day count, :class:`KeyMaterialError` when openssl is missing or fails.
    """
    out = Path(out)
    if not _NAME.match(fleet):
        raise ValueError(f"fleet name {fleet!r}: 1-64 of letters, digits and _ - . :")
    agents = list(dict.fromkeys(agents))
    if not agents:
        raise ValueError("name at least one agent (--agent gcs --agent r1 ...)")
    for a in agents:
        if not _NAME.match(a):
            raise ValueError(f"agent id {a!r}: 1-64 of letters, digits and _ - . :")
    for s in sans:
        if not _SAN.match(s):
            raise ValueError(f"SAN {s!r} must look like DNS:host.example or IP:10.0.0.5")
    if not 1 <= days <= 36500:
        raise ValueError(f"days must be 1..36500, got {days}")
    if (out / "fleet.key").exists() and not overwrite:
        raise KeyMaterialError(f"{out / 'fleet.key'} exists: refusing to replace a fleet's keys "
                               "(pass --force to make new ones; every host then needs them)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "agents").mkdir(exist_ok=True)
    m = FleetMaterial(root=out.resolve(), fleet=fleet, agents=agents, created=time.time())

    _write_private(out / m.fleet_key, secrets.token_hex(FLEET_KEY_BYTES) + "\n")

    _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
              "-out", m.ca_key], out)
    os.chmod(out / m.ca_key, 0o600)
    _openssl(["req", "-x509", "-new", "-key", m.ca_key, "-sha256", "-days", str(days),
              "-subj", f"/O=magicmap/CN=magicmap fleet {fleet} CA",
              "-addext", "basicConstraints=critical,CA:TRUE",
              "-addext", "keyUsage=critical,keyCertSign,cRLSign",
              "-out", m.ca_cert], out)
    m.ca_sha256 = _fingerprint(out / m.ca_cert)

    users = []
    for a in agents:
        key, cert, csr, ext = (f"agents/{a}.key", f"agents/{a}.pem", f"agents/{a}.csr",
                               f"agents/{a}.ext")
        _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
                  "-out", key], out)
        os.chmod(out / key, 0o600)
        _openssl(["req", "-new", "-key", key, "-subj", f"/O=magicmap {fleet}/CN={a}",
                  "-out", csr], out)
        alt = ",".join([f"DNS:{a}", "DNS:localhost", "IP:127.0.0.1", *sans])
        (out / ext).write_text(
            "basicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
            f"subjectAltName={alt}\n")
        _openssl(["x509", "-req", "-in", csr, "-CA", m.ca_cert, "-CAkey", m.ca_key,
                  "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-sha256",
                  "-extfile", ext, "-out", cert], out)
        (out / csr).unlink()
        (out / ext).unlink()
        password = secrets.token_urlsafe(24)
        _write_private(out / f"agents/{a}.password", password + "\n")
        users.append(f"{a}:{password}")
        m.certs[a], m.keys[a], m.passwords[a] = cert, key, f"agents/{a}.password"
    _write_private(out / m.users, "\n".join(users) + "\n")
    (out / "manifest.json").write_text(json.dumps(m.manifest(), indent=2) + "\n")
    return m


def load_manifest(root: Path) -> FleetMaterial:
    """Read back what :func:`new_fleet_material` wrote (``manifest.json`` in ``root``)."""
    root = Path(root)
    try:
        d = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError) as err:
        raise KeyMaterialError(f"{root}: no readable manifest.json ({err})") from None
    d["root"] = root.resolve()
    return FleetMaterial(**d)
