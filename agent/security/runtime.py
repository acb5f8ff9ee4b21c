"""What the agent runtime calls for fleet security, so its own code changes by a few lines.

``AgentSecurity(cfg.security, agent_id)`` gives the agent:

* ``key`` - the fleet key (bytes) to sign with, or None (an unsigned fleet, as before);
* ``decode_live(data, key)`` - a live sample: signature (when keyed) and replay window checked;
* ``decode_stored(data, key)`` - one's own store or a resync reply: signature checked, no replay
  check (old envelopes are re-delivered on purpose; the store makes them no-ops);
* ``transport_options(opts)`` - the transport options with Zenoh mTLS / usrpwd / ACL added when
  ``security.zenoh_material`` names a folder from ``magicmap keys new`` (endpoints become
  ``tls/``).

The config section (``[security]`` in a host file) is ``agent.config.SecurityConfig``.
"""

from __future__ import annotations

from typing import Any

from agent.security.fleet_auth import FleetAuth
from protocol import envelope
from protocol.envelope import Envelope


class AgentSecurity:
    def __init__(self, cfg: Any, agent_id: str) -> None:
        self.cfg = cfg
        self.agent_id = agent_id
        key_file = getattr(cfg, "fleet_key", None) if cfg is not None else None
        self.auth = FleetAuth.from_file(key_file) if key_file is not None else None
        self.key = self.auth._key if self.auth is not None else None

    def decode_live(self, data: bytes, key_expr: str | None) -> Envelope:
        if self.auth is None:
            return envelope.decode(data, key_expr=key_expr)
        return self.auth.open(data, key_expr, live=True)

    def decode_stored(self, data: bytes, key_expr: str | None) -> Envelope:
        if self.auth is None:
            return envelope.decode(data, key_expr=key_expr)
        return self.auth.open(data, key_expr, live=False)

    def transport_options(self, opts):
        material = getattr(self.cfg, "zenoh_material", None) if self.cfg is not None else None
        if material is None:
            return opts
        from agent.security.material import load_manifest
        from agent.security.zenoh_security import (
            SecureTransportOptions,
            for_agent,
            tls_endpoints,
        )

        m = load_manifest(material)
        tls = bool(getattr(self.cfg, "zenoh_tls", True))
        sec = for_agent(m, self.agent_id, tls=tls,
                        usrpwd=bool(getattr(self.cfg, "zenoh_usrpwd", True)),
                        masters=list(getattr(self.cfg, "masters", []) or []))
        fields = opts.model_dump()
        if tls:
            fields["listen"] = tls_endpoints(fields["listen"])
            fields["connect"] = tls_endpoints(fields["connect"])
        return SecureTransportOptions(**fields, security=sec, acl_agents=tuple(m.agents))
