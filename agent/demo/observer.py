"""A read-only client of a fleet's queryables: graph, digest and map of any agent.

Used by ``magicmap query`` and by the demo to read every agent's end state over Zenoh, the way
an operator's laptop would. It opens a plain Zenoh session and declares nothing (no liveliness
token), so the fleet never mistakes it for a member and never tries to resync with it.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from agent.transport.queries import WAIT_PARAM
from protocol import envelope, keys
from protocol.digest import Digest
from protocol.errors import DecodeError

#: the largest graph reply (JSON) an observer parses
MAX_GRAPH_REPLY_BYTES = 64 * 1024 * 1024


class FleetObserver:
    """``FleetObserver(fleet, connect=[...])``; use as a context manager or call ``close()``."""

    def __init__(self, fleet: str, connect: list[str], mode: str = "peer",
                 multicast_scouting: bool = False, identity=None) -> None:
        """``identity``: an ``agent.security.runtime.Identity`` (an operator's, say) to speak
        to a secured fleet: mutual TLS with its certificate (``tcp/`` endpoints become
        ``tls/``) under the roster's ACL; ``self.signer`` then signs what it puts."""
        self.fleet = keys.check_name(fleet, "fleet")
        self.signer = None if identity is None else identity.signer
        self.gate = None
        if identity is not None:
            from agent.security.signing import FleetGate

            self.gate = FleetGate(identity.roster)
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        if identity is not None:
            from agent.security.runtime import zenoh_security
            from agent.security.zenoh_security import apply_security, tls_endpoints

            connect = tls_endpoints(connect)
            apply_security(conf, zenoh_security(identity))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("listen/endpoints", json.dumps([]))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
        self.session = zenoh.open(conf)

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> FleetObserver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _get(self, key: str, params: dict[str, str] | None = None,
             timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        # ``wait``: how long we wait (wall s); an agent whose budget would hold the reply
        # longer drops it rather than pay for an answer nobody reads
        params = {**(params or {}), WAIT_PARAM: f"{timeout_s:g}"}
        selector = key + "?" + ";".join(f"{k}={v}" for k, v in params.items())
        out = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def graph(self, agent: str, timeout_s: float = 5.0,
              summary: bool = False) -> dict[str, Any] | None:
        """The agent's pose-graph snapshot (JSON), or None if it did not answer; ``summary``
        asks for the counts only (no nodes and edges), which costs the agent little budget."""
        params = {"summary": "1"} if summary else None
        for _key, data in self._get(keys.agent_graph(self.fleet, agent), params, timeout_s):
            if len(data) > MAX_GRAPH_REPLY_BYTES:
                continue  # from outside: bounded (a fleet of thousands of submaps is ~10 MB)
            try:
                snap = json.loads(data)
            except (ValueError, RecursionError):
                continue
            if isinstance(snap, dict):
                return snap
        return None

    def digest(self, agent: str, compact: bool = False,
               timeout_s: float = 5.0) -> Digest | None:
        params = {"compact": "1"} if compact else None
        for key, data in self._get(keys.agent_digest(self.fleet, agent), params, timeout_s):
            try:  # signed by the agent, checked against the roster when secured
                body = (self.gate.open(data, key, "resync") if self.gate is not None
                        else envelope.decode(data, key_expr=key)).body
            except DecodeError:
                continue
            if isinstance(body, Digest) and body.agent == agent:
                return body
        return None

    def map(self, agent: str, params: dict[str, str] | None = None,
            timeout_s: float = 30.0) -> bytes | None:
        for _key, data in self._get(keys.agent_map(self.fleet, agent), params, timeout_s):
            return data
        return None

    def put(self, key: str, payload: bytes) -> None:
        """Publish one payload (the operator's constraints); the fleet stores and applies it."""
        self.session.put(keys.check_key(key), payload)

    def agents(self, timeout_s: float = 2.0) -> list[str]:
        """Agents whose liveliness token is visible now."""
        out = []
        for reply in self.session.liveliness().get(keys.agent_liveliness_all(self.fleet),
                                                   timeout=timeout_s):
            if reply.ok is not None:
                out.append(keys.parse(str(reply.ok.key_expr)).agent)
        return sorted(a for a in out if a)


def add_connection_args(p) -> None:
    """``--config HOST.toml`` (fleet and endpoints of that host) or ``--fleet`` + ``--connect``."""
    p.add_argument("--config", help="a host config of the fleet: use its fleet name and connect "
                                    "to its listen endpoints (e.g. deploy/small/gcs.toml)")
    p.add_argument("--fleet", help="fleet name (overrides the config's)")
    p.add_argument("--connect", action="append", default=[],
                   help="Zenoh endpoint of an agent, e.g. tcp/127.0.0.1:7450 (repeatable)")
    p.add_argument("--scout", action="store_true",
                   help="find agents by multicast scouting instead of explicit endpoints")
    p.add_argument("--material", help="fleet material folder (ca.pem, roster.json, "
                                      "agents/<id>.*) to speak to a secured fleet (default: "
                                      "the --config host's security.material)")
    p.add_argument("--as", dest="identity", metavar="ID",
                   help="the roster identity to speak as (default: the roster's one operator)")
    p.add_argument("--insecure", action="store_true",
                   help="plain Zenoh, nothing signed: only for a fleet run insecure")


def observer_from_args(args) -> FleetObserver:
    """The observer the command-line arguments describe; ValueError says what is missing."""
    fleet, connect = args.fleet, list(args.connect)
    material, insecure = args.material, args.insecure
    if args.config:
        from agent.config import load_config

        cfg = load_config(args.config)
        fleet = fleet or cfg.fleet.name
        connect = connect or [ep.replace("0.0.0.0", "127.0.0.1") for ep in cfg.zenoh.listen]
        material = material or cfg.security.material
        insecure = insecure or (material is None and cfg.security.insecure)
    if not fleet:
        raise ValueError("say which fleet: --config HOST.toml or --fleet NAME")
    if not connect and not args.scout:
        raise ValueError("say where the fleet is: --config HOST.toml, --connect ENDPOINT or "
                         "--scout")
    identity = None
    if not insecure:
        if material is None:
            raise ValueError("a secured fleet needs an identity: --material DIR (and --as ID) "
                             "or --config HOST.toml with security.material; --insecure only "
                             "for a fleet run insecure")
        from agent.security.runtime import tool_identity

        identity = tool_identity(material, fleet, args.identity)
    return FleetObserver(fleet, connect, multicast_scouting=args.scout, identity=identity)
