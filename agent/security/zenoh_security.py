"""Zenoh's own gates for a fleet: mutual TLS tied to agent names, and an ACL that denies by
default.

* **mTLS** (``transport/link/tls``, ``enable_mtls``): a session is admitted only if both ends
  hold a certificate of the fleet CA; ``verify_name_on_connect`` makes the connecting side check
  that the listener's certificate names the host it dialled (every certificate carries its
  agent id as CN and DNS SAN, plus ``localhost``/``127.0.0.1`` and the SANs given to
  ``magicmap keys new``). Endpoints become ``tls/<host>:<port>``.
* **access control** (``access_control``), deny by default, subjects by certificate common
  name (the agent id): each agent lets each roster member do only what its role needs - put
  under its own ``robots/<id>/**`` (a robot), match constraints under any robot, lockdowns (a
  master), operator input (an operator, or a ground station running the operator's console);
  subscribe and query in the fleet's key-space;
  answer (queryables, replies) resync's item fetches, and for ``agents/<id>/...`` (its map,
  graph, digest; its liveliness token) and ``frames/<id>`` (its frames: the ACL cannot see
  inside one, the envelope checks do) only as itself; ``delete`` and everything outside the fleet's
  key-space for nobody. Enforced by every receiving peer on ingress. A ``router`` (between
  sites) relays every put in the key-space: it enforces the same rules on its own clients'
  ingress, so a put enters the fleet only through a hop that checked its sender's name.

Zenoh reads the ACL when a session opens; a revocation is enforced by the envelope signatures
(``agent.security.signing``) at once, and by the ACL once the agent has reopened its session on
the new roster (``AgentSecurity.apply_roster``, the same cycle: a revoked agent gets no rules).

:func:`apply_security` writes these into a ``zenoh.Config``; :class:`SecureTransportOptions` is
``agent.transport.TransportOptions`` with a ``security`` field.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import zenoh
from pydantic import BaseModel, ConfigDict

from agent.transport import TransportOptions

#: every message kind Zenoh's ACL filters
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


class ZenohSecurity(BaseModel):
    """The Zenoh-level security settings of one agent (all paths absolute)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ca_cert: Path
    cert: Path
    key: Path
    verify_name_on_connect: bool = True
    fleet: str
    roles: tuple[tuple[str, str], ...] = ()
    """(agent id, role) of every active roster member: the ACL's subjects. Empty: no ACL."""


def for_agent(root: Path, agent: str, fleet: str, roles: Mapping[str, str],
              verify_name: bool = True) -> ZenohSecurity:
    """The settings agent ``agent`` uses, from a folder laid out as ``magicmap keys new``
    writes it (``ca.pem``, ``agents/<id>.pem``, ``agents/<id>.key``)."""
    root = Path(root).resolve()
    return ZenohSecurity(ca_cert=root / "ca.pem", cert=root / f"agents/{agent}.pem",
                         key=root / f"agents/{agent}.key", verify_name_on_connect=verify_name,
                         fleet=fleet, roles=tuple(sorted(roles.items())))


def _rule(rid: str, messages: Sequence[str], key_exprs: Sequence[str],
          flows: Sequence[str] = ("ingress", "egress")) -> dict:
    return {"id": rid, "messages": list(messages), "flows": list(flows),
            "permission": "allow", "key_exprs": list(key_exprs)}


def acl_rules(fleet: str, roles: Mapping[str, str]) -> dict:
    """The ACL every agent (and router) of ``fleet`` applies to its peers (deny by default).

    Ingress is what a peer may send here; egress what this node may send to a peer (broad:
    the fleet's own key-space, the peer's ingress rules narrow it)."""
    f = f"magicmap/{fleet}"
    items = [f"{f}/robots/**", f"{f}/master/**", f"{f}/operator/**"]
    rules = [
        _rule("fleet-read", ["declare_subscriber", "query", "liveliness_query",
                             "declare_liveliness_subscriber"], [f"{f}/**"]),
        _rule("fleet-deliver", ["put", "reply", "declare_queryable", "liveliness_token"],
              [f"{f}/**"], flows=["egress"]),
        # any member serves resync's item fetches (signed items, relayed by whoever holds them)
        _rule("serve-items", ["declare_queryable", "reply"], items, flows=["ingress"]),
        _rule("put-match", ["put"], [f"{f}/robots/*/constraints/*"], flows=["ingress"]),
        _rule("put-lockdowns", ["put"], [f"{f}/master/lockdowns/**"], flows=["ingress"]),
        # operator input (constraints, switches): from an operator's host, or a ground
        # station running the operator's console (agent/web/); the operator's signature is
        # what authorises it (agent.security.policy)
        _rule("put-operator", ["put"], [f"{f}/operator/**"], flows=["ingress"]),
        _rule("relay", ["put", "reply", "declare_queryable", "liveliness_token"], [f"{f}/**"],
              flows=["ingress"]),
    ]
    members = sorted(roles)
    subjects = [{"id": "members", "cert_common_names": members}] if members else []
    policies = [{"id": "members", "rules": ["fleet-read", "fleet-deliver", "serve-items",
                                            "put-match"],
                 "subjects": ["members"]}] if members else []
    for group, allowed, rule in (("masters", ("master",), "put-lockdowns"),
                                 ("operators", ("operator", "master", "gcs"), "put-operator"),
                                 ("routers", ("router",), "relay")):
        names = sorted(a for a, r in roles.items() if r in allowed)
        if names:
            subjects.append({"id": group, "cert_common_names": names})
            policies.append({"id": group, "rules": [rule], "subjects": [group]})
    for a in members:
        # only agent a answers for agents/<a>/... (its map, graph, digest) and holds its token
        own = [_rule(f"agent-{a}", ["declare_queryable", "reply"], [f"{f}/agents/{a}/**"],
                     flows=["ingress"]),
               # its frames (protocol.frames): each envelope in one is checked as if put alone
               _rule(f"frames-{a}", ["put"], [f"{f}/frames/{a}"], flows=["ingress"]),
               _rule(f"token-{a}", ["liveliness_token"], [f"{f}/agents/{a}"],
                     flows=["ingress"])]
        if roles[a] == "robot":
            own.append(_rule(f"own-{a}", ["put"], [f"{f}/robots/{a}/**"], flows=["ingress"]))
        rules.extend(own)
        subjects.append({"id": f"agent-{a}", "cert_common_names": [a]})
        policies.append({"id": f"agent-{a}", "rules": [r["id"] for r in own],
                         "subjects": [f"agent-{a}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def apply_security(conf: zenoh.Config, sec: ZenohSecurity) -> zenoh.Config:
    """Write ``sec`` into ``conf`` (TLS files, ACL); returns ``conf``."""
    tls = {"root_ca_certificate": str(sec.ca_cert), "enable_mtls": True,
           "listen_private_key": str(sec.key), "listen_certificate": str(sec.cert),
           "connect_private_key": str(sec.key), "connect_certificate": str(sec.cert),
           "verify_name_on_connect": sec.verify_name_on_connect}
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if sec.roles:
        conf.insert_json5("access_control", json.dumps(acl_rules(sec.fleet, dict(sec.roles))))
    return conf


def tls_endpoints(endpoints: Sequence[str]) -> list[str]:
    """``tcp/host:port`` -> ``tls/host:port`` (other schemes unchanged)."""
    return ["tls/" + e[4:] if e.startswith("tcp/") else e for e in endpoints]


class SecureTransportOptions(TransportOptions):
    """``TransportOptions`` plus Zenoh security; ``zenoh_config()`` includes it."""

    security: ZenohSecurity | None = None

    def zenoh_config(self) -> zenoh.Config:
        conf = super().zenoh_config()
        if self.security is not None:
            apply_security(conf, self.security)
        return conf


__all__ = ["ACL_MESSAGES", "SecureTransportOptions", "ZenohSecurity", "acl_rules",
           "apply_security", "for_agent", "tls_endpoints"]
