"""What the agent runtime (and the operator's tools) call for fleet security.

``AgentSecurity(cfg.security, agent_id, fleet, role)`` gives an agent:

* ``signer`` - its Ed25519 signer (``envelope.encode(..., signer=...)``), None when insecure;
* ``open(data, key, source)`` - an incoming envelope verified against the roster, authorised
  and (``live``) replay-checked (``agent.security.signing.FleetGate``); ``source`` is ``live``
  (a sample), ``resync`` (a resync reply) or ``stored`` (one's own store at start);
* ``poll()`` - re-reads ``roster.json`` when it changed (at most every ``roster_poll_s``): a
  newer, valid roster replaces the current one at once (revocations, rotated keys; the agent's
  own rotated ``.sign`` is loaded when the roster names its new key), no restart;
* ``transport_options(opts)`` - the transport options with Zenoh mTLS and the deny-by-default
  ACL (endpoints become ``tls/``); ``apply_roster(transport)`` - after a roster update that
  changed who is active (a revocation), the Zenoh session reopened with the new ACL (Zenoh
  reads its ACL when a session opens), the agent running on.

Secure by default: without ``security.material`` it raises :class:`SecurityError` saying how
to make the material, unless ``security.insecure = true`` (then ``warn_insecure`` logs a
warning at start and every minute, and nothing is signed or checked).

The material folder holds (what ``magicmap keys new`` writes; a host needs only its own
agent's files): ``ca.pem``, ``roster.json``, ``agents/<id>.pem``, ``agents/<id>.key``,
``agents/<id>.sign``.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

from agent.security.material import KeyMaterialError, load_ca_public, load_signer
from agent.security.roster import Roster, RosterError, load_roster
from agent.security.signing import FleetGate, Signer, Source
from protocol import envelope
from protocol.envelope import Envelope

log = logging.getLogger("agent.security")

INSECURE_WARNING_PERIOD_S = 60.0


class SecurityError(RuntimeError):
    """The agent cannot start securely (no material, or material that does not fit it)."""


def how_to_make(agent_id: str, fleet: str) -> str:
    return (f"agent {agent_id!r} has no fleet material: make it with `magicmap keys new --out "
            f"secrets --fleet {fleet} --master gcs --robot {agent_id} ...`, copy ca.pem, "
            f"roster.json and agents/{agent_id}.* to this host and set [security] material = "
            f"\"secrets\" in its config; or, on a closed test bench only, security.insecure = "
            "true")


def _expected_role(role: str, master: bool) -> str:
    if role == "robot":
        return "robot"
    return "master" if master else "gcs"


class Identity:
    """One fleet identity read from a material folder: roster, signer, TLS files."""

    def __init__(self, material: Path, agent_id: str, fleet: str) -> None:
        self.root = Path(material)
        self.agent_id = agent_id
        self.fleet = fleet
        try:
            self.ca_public = load_ca_public(self.root / "ca.pem")
            self.roster = load_roster(self.root / "roster.json", self.ca_public)
        except (KeyMaterialError, RosterError) as err:
            raise SecurityError(str(err)) from None
        if self.roster.fleet != fleet:
            raise SecurityError(f"{self.root / 'roster.json'} is fleet {self.roster.fleet!r}'s "
                                f"roster, not {fleet!r}'s")
        member = self.roster.member(agent_id)
        if member is None or member.revoked:
            state = "not in" if member is None else "revoked in"
            raise SecurityError(f"agent {agent_id!r} is {state} the roster "
                                f"{self.root / 'roster.json'} (version {self.roster.version})")
        self.role = member.role
        self.signer = self._load_signer(member.key)
        for f in (self.cert, self.tls_key):
            if not f.is_file():
                raise SecurityError(f"{f}: missing (made by `magicmap keys new`)")

    @property
    def cert(self) -> Path:
        return self.root / f"agents/{self.agent_id}.pem"

    @property
    def tls_key(self) -> Path:
        return self.root / f"agents/{self.agent_id}.key"

    def _load_signer(self, roster_key: bytes) -> Signer:
        path = self.root / f"agents/{self.agent_id}.sign"
        try:
            signer = load_signer(path, self.agent_id)
        except KeyMaterialError as err:
            raise SecurityError(str(err)) from None
        if signer.public != roster_key:
            raise SecurityError(f"{path}: this signing key is not the one the roster lists for "
                                f"{self.agent_id!r} (copy the agent's current .sign file, or "
                                "the roster that matches it)")
        return signer


class AgentSecurity:
    """An agent's signer, gate and Zenoh settings (see the module docstring)."""

    def __init__(self, cfg: Any, agent_id: str, fleet: str, role: str = "gcs",
                 master: bool = False, time_fn=time.monotonic) -> None:
        self.cfg = cfg
        self.agent_id = agent_id
        self.fleet = fleet
        self._time = time_fn
        material = getattr(cfg, "material", None) if cfg is not None else None
        self.insecure = material is None
        self.identity: Identity | None = None
        self._operator: Identity | None = None
        self.gate: FleetGate | None = None
        self._next_warning = 0.0
        self._next_poll = 0.0
        self._roster_stat: tuple[int, int] | None = None
        self.roster_updates = 0
        self._acl_version: int | None = None
        self.acl_reopens = 0
        if material is None:
            if not (cfg is not None and getattr(cfg, "insecure", False)):
                raise SecurityError(how_to_make(agent_id, fleet))
            return
        if not (Path(material) / "roster.json").is_file():
            raise SecurityError(f"{material}: no roster.json there. " + how_to_make(agent_id,
                                                                                   fleet))
        self.identity = Identity(Path(material), agent_id, fleet)
        want = _expected_role(role, master)
        if self.identity.role != want:
            raise SecurityError(f"agent {agent_id!r} is configured as a {want} but the roster "
                                f"gives it role {self.identity.role!r}")
        self.gate = FleetGate(self.identity.roster)
        self._roster_stat = self._stat()
        self._acl_version = self.identity.roster.version  # the ACL the session opens with

    def operator_identity(self, operator: str | None) -> Identity:
        """The operator identity this agent's console signs operator input as: ``operator``,
        or the roster's one operator, from this agent's material (its ``agents/<id>.sign``
        must be there). Raises :class:`SecurityError` saying why not (also when insecure)."""
        if self.identity is None:
            raise SecurityError("an insecure agent holds no operator identity")
        if self._operator is not None and self._operator.agent_id in (operator, None):
            return self._operator
        try:
            ident = tool_identity(self.identity.root, self.fleet, operator)
        except ValueError as err:
            raise SecurityError(f"no operator identity for the console: {err}") from None
        if ident.role != "operator":
            raise SecurityError(f"{ident.agent_id!r} is a {ident.role}, not an operator: "
                                "operator input is signed by an operator identity")
        self._operator = ident
        return ident

    # --- signing and opening ------------------------------------------------------------------

    @property
    def signer(self) -> Signer | None:
        return None if self.identity is None else self.identity.signer

    @property
    def roster(self) -> Roster | None:
        return None if self.gate is None else self.gate.roster

    def open(self, data: bytes, key_expr: str, source: Source = "live") -> Envelope:
        if self.gate is None:
            return envelope.decode(data, key_expr=key_expr)
        return self.gate.open(data, key_expr, source)

    def decode_live(self, data: bytes, key_expr: str) -> Envelope:
        return self.open(data, key_expr, "live")

    def decode_resync(self, data: bytes, key_expr: str) -> Envelope:
        return self.open(data, key_expr, "resync")

    def decode_stored(self, data: bytes, key_expr: str) -> Envelope:
        return self.open(data, key_expr, "stored")

    def remember(self, env: Envelope) -> None:
        """Note a stored envelope's (sender, seq) in the replay window, so a recording of it
        played back live is refused as ``replay`` (called for each item replayed at start)."""
        if self.gate is not None:
            self.gate.guard.accept(env.sender, env.seq)

    def is_member(self, agent: str) -> bool:
        """An active roster member (always True when insecure)."""
        return self.gate is None or self.gate.roster.role(agent) is not None

    # --- roster updates and warnings ------------------------------------------------------------

    def _stat(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.identity.root / "roster.json")  # type: ignore[union-attr]
        except OSError:
            return None
        return st.st_mtime_ns, st.st_size

    def poll(self, force: bool = False) -> str | None:
        """Reload ``roster.json`` if it changed; returns a line saying what happened, or None."""
        if self.identity is None:
            return None
        now = self._time()
        if not force and now < self._next_poll:
            return None
        self._next_poll = now + float(getattr(self.cfg, "roster_poll_s", 2.0))
        st = self._stat()
        if st is None or st == self._roster_stat:
            return None
        self._roster_stat = st
        ident = self.identity
        try:
            new = load_roster(ident.root / "roster.json", ident.ca_public)
            self.gate.update(new)  # type: ignore[union-attr]
        except RosterError as err:
            msg = f"{self.agent_id}: roster not updated: {err}"
            log.warning(msg)
            return msg
        self.roster_updates += 1
        msg = (f"{self.agent_id}: roster version {new.version}: {len(new.active())} active "
               f"agents, revoked {sorted(a for a, m in new.members.items() if m.revoked)}")
        me = new.member(self.agent_id)
        if me is None or me.revoked:
            msg += "; this agent is no longer in it: its messages are refused by every peer"
        elif me.key != ident.signer.public:
            try:
                ident.signer = ident._load_signer(me.key)
                msg += "; own signing key rotated"
            except SecurityError as err:
                msg += f"; own signing key NOT rotated ({err})"
        log.warning(msg)
        return msg

    def stats(self) -> dict[str, Any]:
        """What the agent reports: insecure or not, roster updates taken, the roster version in
        force, and the roster version whose ACL its Zenoh session runs (``acl_version``)."""
        return {"insecure": self.insecure, "roster_updates": self.roster_updates,
                "roster_version": None if self.roster is None else self.roster.version,
                "acl_version": self._acl_version, "acl_reopens": self.acl_reopens}

    def warn_insecure(self) -> bool:
        """Log the insecure-mode warning when due (at start, then once a minute)."""
        if not self.insecure:
            return False
        now = self._time()
        if now < self._next_warning:
            return False
        self._next_warning = now + INSECURE_WARNING_PERIOD_S
        log.warning("%s: INSECURE: security.insecure = true: envelopes are neither signed nor "
                    "checked, Zenoh links are plain TCP; anyone who can reach this host can "
                    "write the map", self.agent_id)
        return True

    # --- Zenoh -----------------------------------------------------------------------------------

    def transport_options(self, opts):
        if self.identity is None or not getattr(self.cfg, "zenoh_tls", True):
            return opts
        return secure_transport_options(opts, self.identity,
                                        bool(getattr(self.cfg, "verify_name", True)),
                                        roster=self.roster)

    async def apply_roster(self, transport) -> bool:
        """Bring ``transport``'s Zenoh ACL up to the current roster: when the roster's active
        members or roles differ from those its session was opened with (a revocation, an
        added agent), reopen the session (``Transport.reopen``) with the new rules; the
        agent's certificate and key files are read again too. True when it reopened. Call it
        once a cycle: it does nothing until :meth:`poll` took a newer roster; a reopen that
        fails is tried again on the next call."""
        roster = self.roster
        sec = getattr(getattr(transport, "options", None), "security", None)
        if sec is None or roster is None or roster.version == self._acl_version:
            return False
        want = zenoh_security(self.identity, sec.verify_name_on_connect, roster)
        if want != sec:
            from agent.transport import TransportError

            try:
                await transport.reopen(self.transport_options(transport.options))
            except TransportError as err:
                log.error("%s: Zenoh ACL not updated (tried again next cycle): %s",
                          self.agent_id, err)
                return False
            self.acl_reopens += 1
            log.warning("%s: Zenoh session reopened with roster version %d's access control",
                        self.agent_id, roster.version)
        self._acl_version = roster.version
        return want != sec


def tool_identity(material: str | Path, fleet: str, agent_id: str | None = None) -> Identity:
    """The identity an operator's tool (``query``, ``operator``, an observer) speaks as:
    ``agent_id``, or the roster's one ``operator``. Raises ValueError saying why not."""
    try:
        if agent_id is None:
            from agent.security.material import load_ca_public

            roster = load_roster(Path(material) / "roster.json",
                                 load_ca_public(Path(material) / "ca.pem"))
            ops = [a for a in roster.active() if roster.members[a].role == "operator"]
            if len(ops) != 1:
                raise ValueError(f"{material}: the roster has {len(ops)} operators "
                                 f"({', '.join(ops)}): say which with --as ID")
            agent_id = ops[0]
        return Identity(Path(material), agent_id, fleet)
    except (SecurityError, RosterError, KeyMaterialError) as err:
        raise ValueError(str(err)) from None


def zenoh_security(identity: Identity, verify_name: bool = True,
                   roster: Roster | None = None):
    """The Zenoh mTLS + ACL settings of ``identity`` (its certificate, the roles of
    ``roster``, by default the one it was loaded with)."""
    from agent.security.zenoh_security import ZenohSecurity

    roster = identity.roster if roster is None else roster
    roles = {a: roster.members[a].role for a in roster.active()}
    return ZenohSecurity(ca_cert=(identity.root / "ca.pem").resolve(),
                         cert=identity.cert.resolve(), key=identity.tls_key.resolve(),
                         verify_name_on_connect=verify_name, fleet=identity.fleet,
                         roles=tuple(sorted(roles.items())))


def router_security(material: str | Path, router_id: str, verify_name: bool = True,
                    roster: Roster | None = None):
    """The Zenoh mTLS + ACL settings of router ``router_id`` (role ``router`` in ``roster``,
    by default the one of ``material``); SecurityError says why not."""
    from agent.security.zenoh_security import ZenohSecurity

    root = Path(material)
    if roster is None:
        try:
            roster = load_roster(root / "roster.json", load_ca_public(root / "ca.pem"))
        except (KeyMaterialError, RosterError) as err:
            raise SecurityError(str(err)) from None
    if roster.role(router_id) != "router":
        raise SecurityError(f"{router_id!r} is not an active router of the roster "
                            f"{root / 'roster.json'} (make it with keys new/add --router)")
    for f in (root / f"agents/{router_id}.pem", root / f"agents/{router_id}.key"):
        if not f.is_file():
            raise SecurityError(f"{f}: missing (made by `magicmap keys new --router`)")
    roles = {a: roster.members[a].role for a in roster.active()}
    return ZenohSecurity(ca_cert=(root / "ca.pem").resolve(),
                         cert=(root / f"agents/{router_id}.pem").resolve(),
                         key=(root / f"agents/{router_id}.key").resolve(),
                         verify_name_on_connect=verify_name, fleet=roster.fleet,
                         roles=tuple(sorted(roles.items())))


def secure_transport_options(opts, identity: Identity, verify_name: bool = True,
                             roster: Roster | None = None):
    """``opts`` with mTLS (this identity's certificate) and the ACL of ``roster`` (default:
    the identity's); ``tls/`` links. ``opts`` may already be secure (its security replaced)."""
    from agent.security.zenoh_security import SecureTransportOptions, tls_endpoints

    sec = zenoh_security(identity, verify_name, roster)
    fields = opts.model_dump()
    fields.pop("security", None)
    fields["listen"] = tls_endpoints(fields["listen"])
    fields["connect"] = tls_endpoints(fields["connect"])
    return SecureTransportOptions(**fields, security=sec)


__all__ = ["AgentSecurity", "Identity", "SecurityError", "how_to_make", "router_security",
           "secure_transport_options", "tool_identity", "zenoh_security"]
