"""Zenoh's own gates for a fleet: TLS with client certificates, user/password, access control.

What each one stops (zenoh-python 1.10; each tested on loopback in ``tests/test_auth_*.py``):

* **mTLS** (``transport/link/tls`` with ``enable_mtls``): a session is admitted only if its
  certificate chains to the fleet CA, in both directions. Endpoints become ``tls/<host>:<port>``.
  ``verify_name_on_connect`` is off by default because fleet membership is "holds a certificate
  of our CA", not "is reachable under this DNS name"; turn it on when the certificates carry the
  hosts' addresses (``magicmap keys new --san IP:...``).
* **usrpwd** (``transport/auth/usrpwd``): each agent logs in as its id with its password; a
  listener checks the fleet dictionary (``users.txt``). Works on plain TCP too.
* **access control** (``access_control``): rules on what an authenticated peer may do; here,
  only master agents may put lockdowns (``master/**``) and operator constraints, so a robot's
  compromised credentials cannot re-anchor the fleet's map. Agents are named by user name.

:func:`apply_security` writes these into a ``zenoh.Config``. :class:`SecureTransportOptions` is
``agent.transport.TransportOptions`` with a ``security`` field, usable wherever the runtime builds
a transport, without changing the transport itself.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh
from pydantic import BaseModel, ConfigDict

from agent.security.material import FleetMaterial, KeyMaterialError, load_manifest
from agent.transport import TransportOptions


class ZenohSecurity(BaseModel):
    """The Zenoh-level security settings of one agent (all paths absolute)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ca_cert: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    verify_name_on_connect: bool = False
    user: str | None = None
    password: str | None = None
    users_file: Path | None = None
    fleet: str | None = None
    masters: tuple[str, ...] = ()
    """Agent ids allowed to put on ``master/**`` and ``operator/**``; empty: no ACL."""

    @property
    def tls(self) -> bool:
        return self.ca_cert is not None


def for_agent(material: Path | FleetMaterial, agent: str, tls: bool = True, usrpwd: bool = True,
              masters: Sequence[str] = ()) -> ZenohSecurity:
    """The settings agent ``agent`` uses, from the folder ``magicmap keys new`` wrote."""
    m = material if isinstance(material, FleetMaterial) else load_manifest(Path(material))
    if agent not in m.agents:
        raise KeyMaterialError(f"{m.root}: no material for agent {agent!r} (has {m.agents})")
    kw: dict = {"fleet": m.fleet, "masters": tuple(masters)}
    if tls:
        kw.update(ca_cert=m.path(m.ca_cert), cert=m.path(m.certs[agent]),
                  key=m.path(m.keys[agent]))
    if usrpwd:
        kw.update(user=agent, password=m.path(m.passwords[agent]).read_text().strip(),
                  users_file=m.path(m.users))
    return ZenohSecurity(**kw)


def acl_rules(fleet: str, masters: Sequence[str], agents: Sequence[str]) -> dict:
    """Access control: everyone may do everything except put on the master's and operator's
    keys, which only ``masters`` may. Enforced by each receiving peer on ingress."""
    others = [a for a in agents if a not in masters]
    cfg: dict = {"enabled": True, "default_permission": "allow", "rules": [], "subjects": [],
                 "policies": []}
    if others:
        cfg["rules"].append({
            "id": "master-keys", "messages": ["put", "delete"], "flows": ["ingress", "egress"],
            "permission": "deny",
            "key_exprs": [f"magicmap/{fleet}/master/**", f"magicmap/{fleet}/operator/**"]})
        cfg["subjects"].append({"id": "non-masters", "usernames": others})
        cfg["policies"].append({"rules": ["master-keys"], "subjects": ["non-masters"]})
    return cfg


def apply_security(conf: zenoh.Config, sec: ZenohSecurity,
                   agents: Sequence[str] = ()) -> zenoh.Config:
    """Write ``sec`` into ``conf`` (TLS files, usrpwd credentials, ACL); returns ``conf``."""
    if sec.tls:
        if sec.cert is None or sec.key is None:
            raise ValueError("TLS needs the agent's certificate and key besides the CA")
        tls = {"root_ca_certificate": str(sec.ca_cert), "enable_mtls": True,
               "listen_private_key": str(sec.key), "listen_certificate": str(sec.cert),
               "connect_private_key": str(sec.key), "connect_certificate": str(sec.cert),
               "verify_name_on_connect": sec.verify_name_on_connect}
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if sec.user is not None:
        auth: dict = {"user": sec.user, "password": sec.password or ""}
        if sec.users_file is not None:
            auth["dictionary_file"] = str(sec.users_file)
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if sec.masters and sec.fleet and sec.user is not None:
        conf.insert_json5("access_control", json.dumps(acl_rules(sec.fleet, sec.masters,
                                                                 agents)))
    return conf


def tls_endpoints(endpoints: Sequence[str]) -> list[str]:
    """``tcp/host:port`` -> ``tls/host:port`` (other schemes unchanged)."""
    return ["tls/" + e[4:] if e.startswith("tcp/") else e for e in endpoints]


class SecureTransportOptions(TransportOptions):
    """``TransportOptions`` plus Zenoh security; ``zenoh_config()`` includes it."""

    security: ZenohSecurity | None = None
    acl_agents: tuple[str, ...] = ()
    """Every agent id of the fleet (the ACL lists the non-masters by name)."""

    def zenoh_config(self) -> zenoh.Config:
        conf = super().zenoh_config()
        if self.security is not None:
            apply_security(conf, self.security, self.acl_agents)
        return conf
