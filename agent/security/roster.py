"""The fleet roster: who is in the fleet, in which role, under which Ed25519 public key.

A roster is one JSON document, signed by the fleet CA's key (ECDSA P-256, SHA-256)::

    {"format": "magicmap-roster", "schema": 1, "fleet": "magic", "version": 3,
     "issued": 1766230000.0,
     "agents": [{"id": "gcs", "role": "master", "key": "<64 hex: Ed25519 public key>"},
                {"id": "r1", "role": "robot", "key": "...", "retired": ["<old key>"]},
                {"id": "r2", "role": "robot", "key": "...", "revoked": true}],
     "signature": "<hex DER ECDSA signature over the canonical JSON of all other fields>"}

``version`` orders rosters: an agent replaces its roster only by a valid one of the same fleet
with a higher version (:func:`accept_update`), so an old roster replayed cannot undo a
revocation. ``retired`` keys (rotated out) still verify what was stored before, never live
traffic; a ``revoked`` agent's envelopes are refused live and by resync (what others already
stored stays). Everything is bounded (:data:`MAX_ROSTER_BYTES`, :data:`MAX_AGENTS`) and checked
on load; :class:`RosterError` says where and why. Pure except :func:`load_roster` (one read).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from protocol import keys

FORMAT = "magicmap-roster"
SCHEMA = 1
MAX_ROSTER_BYTES = 1 << 20
MAX_AGENTS = 4096
MAX_RETIRED = 8
MAX_VERSION = 2**53
ROLES = ("robot", "gcs", "master", "operator", "router")
"""``robot``: publishes its own submaps, constraints and pose; ``gcs``: a ground station (match
constraints, digests); ``master``: a GCS that may also send lockdowns; ``operator``: a person's
tools (``magicmap operator``, ``query``, the demo's observer), the only source of operator
constraints; ``router``: a Zenoh router joining sites (``magicmap router``): it relays, and
publishes nothing of its own."""
_KEY_HEX = 64
_TOP = frozenset({"format", "schema", "fleet", "version", "issued", "agents", "signature"})
_ENTRY = frozenset({"id", "role", "key", "retired", "revoked"})


class RosterError(ValueError):
    """A roster that cannot be used: unreadable, malformed, oversized, or not signed by the CA."""


@dataclass(frozen=True, slots=True)
class Member:
    """One agent of the roster."""

    id: str
    role: str
    key: bytes  # raw 32-byte Ed25519 public key
    retired: tuple[bytes, ...] = ()
    revoked: bool = False

    @property
    def public_key(self) -> Ed25519PublicKey:
        return Ed25519PublicKey.from_public_bytes(self.key)


@dataclass(frozen=True)
class Roster:
    """A verified roster (construct through :func:`parse_roster` or :func:`sign_roster`)."""

    fleet: str
    version: int
    issued: float
    members: Mapping[str, Member] = field(default_factory=dict)

    def member(self, agent: str) -> Member | None:
        return self.members.get(agent)

    def role(self, agent: str) -> str | None:
        m = self.members.get(agent)
        return None if m is None or m.revoked else m.role

    def active(self) -> list[str]:
        return sorted(a for a, m in self.members.items() if not m.revoked)

    def with_members(self, members: Iterable[Member], version: int | None = None,
                     issued: float | None = None) -> Roster:
        """A new (unsigned) roster with ``members``, the next version by default."""
        return replace(self, members={m.id: m for m in members},
                       version=self.version + 1 if version is None else version,
                       issued=self.issued if issued is None else issued)


# --- canonical form and signature -------------------------------------------------------------


def _body(r: Roster) -> dict:
    agents = []
    for m in sorted(r.members.values(), key=lambda m: m.id):
        e: dict = {"id": m.id, "role": m.role, "key": m.key.hex()}
        if m.retired:
            e["retired"] = [k.hex() for k in m.retired]
        if m.revoked:
            e["revoked"] = True
        agents.append(e)
    return {"format": FORMAT, "schema": SCHEMA, "fleet": r.fleet, "version": r.version,
            "issued": r.issued, "agents": agents}


def canonical_bytes(doc: Mapping) -> bytes:
    """What the CA signs: the JSON of every field but ``signature``, keys sorted, no spaces."""
    return json.dumps({k: v for k, v in doc.items() if k != "signature"}, sort_keys=True,
                      separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def sign_roster(roster: Roster, ca_key: ec.EllipticCurvePrivateKey) -> bytes:
    """The roster file's bytes, signed with the CA's private key (checked: it parses back)."""
    _check(roster)
    doc = _body(roster)
    doc["signature"] = ca_key.sign(canonical_bytes(doc), ec.ECDSA(hashes.SHA256())).hex()
    data = (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()
    parse_roster(data, ca_key.public_key())
    return data


def _check(r: Roster) -> None:
    keys.check_name(r.fleet, "roster fleet")
    if not 1 <= r.version <= MAX_VERSION:
        raise RosterError(f"roster version {r.version} outside 1..{MAX_VERSION}")
    if len(r.members) > MAX_AGENTS:
        raise RosterError(f"roster lists {len(r.members)} agents, more than {MAX_AGENTS}")
    for m in r.members.values():
        keys.check_name(m.id, "agent id")
        if m.role not in ROLES:
            raise RosterError(f"agent {m.id!r}: role {m.role!r} is not one of {ROLES}")
        if len(m.key) != 32 or len(m.retired) > MAX_RETIRED or any(len(k) != 32
                                                                   for k in m.retired):
            raise RosterError(f"agent {m.id!r}: keys must be 32-byte Ed25519 public keys "
                              f"(at most {MAX_RETIRED} retired)")


# --- parsing ----------------------------------------------------------------------------------


def _hexkey(v: object, where: str) -> bytes:
    if not isinstance(v, str) or len(v) != _KEY_HEX:
        raise RosterError(f"{where}: expected {_KEY_HEX} hex characters (an Ed25519 key)")
    try:
        raw = bytes.fromhex(v)
        Ed25519PublicKey.from_public_bytes(raw)
    except ValueError:
        raise RosterError(f"{where}: not a valid Ed25519 public key") from None
    return raw


def _member(e: object, i: int) -> Member:
    where = f"agents[{i}]"
    if not isinstance(e, dict) or not {"id", "role", "key"} <= set(e) <= _ENTRY:
        raise RosterError(f"{where}: expected an object with id, role, key "
                          "(and optionally retired, revoked)")
    try:
        aid = keys.check_name(e["id"], "agent id")
    except keys.InvalidKey as err:
        raise RosterError(f"{where}: {err}") from None
    where = f"agent {aid!r}"
    if e["role"] not in ROLES:
        raise RosterError(f"{where}: role {str(e['role'])[:40]!r} is not one of {ROLES}")
    retired = e.get("retired", [])
    if not isinstance(retired, list) or len(retired) > MAX_RETIRED:
        raise RosterError(f"{where}: retired must be a list of at most {MAX_RETIRED} keys")
    revoked = e.get("revoked", False)
    if not isinstance(revoked, bool):
        raise RosterError(f"{where}: revoked must be true or false")
    return Member(id=aid, role=e["role"], key=_hexkey(e["key"], f"{where} key"),
                  retired=tuple(_hexkey(k, f"{where} retired key") for k in retired),
                  revoked=revoked)


def parse_roster(data: bytes, ca_public: ec.EllipticCurvePublicKey,
                 where: str = "roster") -> Roster:
    """Verify and parse a roster file's bytes against the CA's public key.

    Raises :class:`RosterError` (size, JSON, format, schema, fields, duplicate ids, signature)."""
    if not isinstance(data, bytes | bytearray) or not 0 < len(data) <= MAX_ROSTER_BYTES:
        raise RosterError(f"{where}: must be 1 to {MAX_ROSTER_BYTES} bytes")
    try:
        doc = json.loads(data, parse_constant=_no_constant)
    except (ValueError, RecursionError) as err:
        raise RosterError(f"{where}: not JSON ({str(err)[:120]})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise RosterError(f"{where}: not a magicmap roster (format must be {FORMAT!r})")
    if doc.get("schema") != SCHEMA:
        raise RosterError(f"{where}: roster schema {str(doc.get('schema'))[:20]} is not "
                          f"supported (this build reads schema {SCHEMA})")
    if set(doc) != _TOP:
        raise RosterError(f"{where}: fields must be exactly {sorted(_TOP)}, got "
                          f"{sorted(map(str, doc))[:10]}")
    sig = doc["signature"]
    if not isinstance(sig, str) or not 0 < len(sig) <= 512:
        raise RosterError(f"{where}: signature must be hex text")
    try:
        ca_public.verify(bytes.fromhex(sig), canonical_bytes(doc), ec.ECDSA(hashes.SHA256()))
    except (InvalidSignature, ValueError):
        raise RosterError(f"{where}: the signature does not verify under the fleet CA "
                          "(edited by hand, or another fleet's roster)") from None
    version, issued = doc["version"], doc["issued"]
    if isinstance(version, bool) or not isinstance(version, int) or not (
            1 <= version <= MAX_VERSION):
        raise RosterError(f"{where}: version must be an int in 1..{MAX_VERSION}")
    if isinstance(issued, bool) or not isinstance(issued, int | float) or not math.isfinite(
            issued):
        raise RosterError(f"{where}: issued must be a finite number")
    try:
        fleet = keys.check_name(doc["fleet"], "fleet")
    except keys.InvalidKey as err:
        raise RosterError(f"{where}: {err}") from None
    agents = doc["agents"]
    if not isinstance(agents, list) or len(agents) > MAX_AGENTS:
        raise RosterError(f"{where}: agents must be a list of at most {MAX_AGENTS}")
    members: dict[str, Member] = {}
    for i, e in enumerate(agents):
        m = _member(e, i)
        if m.id in members:
            raise RosterError(f"{where}: agent {m.id!r} is listed twice")
        members[m.id] = m
    return Roster(fleet=fleet, version=version, issued=float(issued), members=members)


def _no_constant(name: str):
    raise ValueError(f"{name} is not allowed")


def load_roster(path: str | Path, ca_public: ec.EllipticCurvePublicKey) -> Roster:
    """:func:`parse_roster` of a file (read at most :data:`MAX_ROSTER_BYTES` + 1 bytes)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_ROSTER_BYTES + 1)
    except OSError as err:
        raise RosterError(f"{p}: cannot read roster: {err.strerror or err}") from None
    return parse_roster(data, ca_public, where=str(p))


def accept_update(current: Roster | None, new: Roster) -> Roster:
    """``new`` if it may replace ``current`` (same fleet, higher version), else RosterError."""
    if current is None:
        return new
    if new.fleet != current.fleet:
        raise RosterError(f"roster update is for fleet {new.fleet!r}, not {current.fleet!r}")
    if new.version <= current.version:
        raise RosterError(f"roster update has version {new.version}, not above the current "
                          f"{current.version}: ignored (an old roster cannot undo a revocation)")
    return new


__all__ = ["FORMAT", "SCHEMA", "ROLES", "MAX_AGENTS", "MAX_ROSTER_BYTES", "Member", "Roster",
           "RosterError", "accept_update", "canonical_bytes", "load_roster", "parse_roster",
           "sign_roster"]
