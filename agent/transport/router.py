"""A Zenoh router process: how a fleet spread over several networks is joined.

``magicmap router --config deploy/routers/router-a.toml`` opens one Zenoh session in router
mode (the eclipse-zenoh package's own router, the same code ``zenohd`` runs, without its
plugins) and keeps it open until SIGTERM, SIGINT or its launcher's death. Agents at a site
connect to their site's router in client mode; routers connect to each other over the link
between the sites and route puts, queries and liveliness among themselves, so each put
crosses the inter-site link once, whatever the number of subscribers behind it.

A router holds nothing and decodes nothing: envelopes stay signed end to end (agents check
them), so a router cannot forge or alter fleet data. See README "Beyond one LAN".

Router config (TOML)::

    [router]
    id = "router-a"                       # a name for logs
    listen = ["tcp/10.1.0.1:7447"]       # where this site's agents and other routers dial in
    connect = ["tcp/10.3.0.1:7447"]      # other sites' routers (retried until reachable)
    lease_s = 10.0                        # a silent link is closed after this (wall seconds)
    material = "secrets"                  # optional: its identity (role router): mTLS + ACL

With material the router follows ``roster.json``: a newer roster that changes who is active
reopens its session under the new ACL (:func:`serve`), as agents do.
"""

from __future__ import annotations

import asyncio
import json
import logging
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from agent.transport.options import check_endpoints

log = logging.getLogger(__name__)

#: wall seconds between checks of which routers and clients this router is linked to (logged
#: when the set changes)
LINK_POLL_S = 1.0


class RouterOptions(BaseModel):
    """One router's settings (the ``[router]`` section of its config)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(pattern=r"^[A-Za-z0-9_\-.]{1,64}$")
    listen: list[str] = Field(min_length=1)
    connect: list[str] = Field(default_factory=list)
    lease_s: float = Field(default=10.0, ge=0.5, le=3600)
    """Link lease (wall seconds), as the agents' ``zenoh.lease_s``: a link to another site
    that fell silent is closed after this, and the other site's agents leave membership."""
    retry_max_s: float = Field(default=2.0, ge=0.1, le=60)
    """Longest wait between tries to reach a router in ``connect`` (Zenoh's default is 4 s):
    after an outage of the link between sites, the link is back within this of its return."""
    multicast_scouting: bool = False
    tx_queue_batches: int = Field(default=16, ge=1, le=16)
    """Zenoh link queue depth (batches); a router forwards a whole site's traffic."""
    drop_wait_ms: float = Field(default=50.0, gt=0, le=1000)
    material: Path | None = None
    """Fleet material (``magicmap keys new ... --router <id>``): the router's links become mutual
    TLS with its certificate (``tcp/`` locators switch to ``tls/``) under the roster's
    deny-by-default ACL, which it enforces on its clients. None: plain links (the agents then
    run ``security.zenoh_tls = false``; envelopes are signed end to end either way)."""
    verify_name: bool = True

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return check_endpoints(v, "tcp/10.1.0.1:7447")

    def zenoh_config(self, security=None) -> zenoh.Config:
        """The router's Zenoh config; ``security`` (a ``ZenohSecurity``): the mTLS and ACL
        settings to run, by default those of ``material``'s roster now."""
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router"))
        listen, connect = self.listen, self.connect
        if self.material is not None:
            from agent.security.runtime import router_security
            from agent.security.zenoh_security import apply_security, tls_endpoints

            listen, connect = tls_endpoints(listen), tls_endpoints(connect)
            if security is None:
                security = router_security(self.material, self.id, self.verify_name)
            apply_security(conf, security)
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": int(min(0.5, self.retry_max_s) * 1000),
             "period_max_ms": int(self.retry_max_s * 1000), "period_increase_factor": 2}))
        queue = "transport/link/tx/queue"
        for prio in ("interactive_high", "data_high", "data"):
            conf.insert_json5(f"{queue}/size/{prio}", str(self.tx_queue_batches))
        conf.insert_json5(f"{queue}/congestion_control/drop/wait_before_drop",
                          str(int(self.drop_wait_ms * 1000)))
        conf.insert_json5("transport/link/tx/lease", str(int(round(self.lease_s * 1000))))
        return conf


class RouterConfigError(ValueError):
    """A router config could not be read or holds a bad value; names file and field."""


def is_router_config(data: dict[str, Any]) -> bool:
    """Does this parsed TOML describe a router (a ``[router]`` section) rather than an agent?"""
    return isinstance(data.get("router"), dict)


def parse_router_config(data: dict[str, Any], where: str = "<router config>") -> RouterOptions:
    extra = sorted(set(data) - {"router"})
    if extra:
        raise RouterConfigError(f"{where}: {', '.join(extra)}: unknown section (a router "
                                "config has only [router])")
    if not is_router_config(data):
        raise RouterConfigError(f"{where}: router: required section is missing")
    try:
        return RouterOptions.model_validate(data["router"])
    except ValidationError as err:
        lines = []
        for e in err.errors():
            loc = ".".join(str(p) for p in ("router", *e["loc"]))
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = "unknown field (misspelt?)"
            lines.append(f"{where}: {loc}: {msg}")
        raise RouterConfigError("\n".join(lines)) from None


def load_router_config(path: str | Path) -> RouterOptions:
    from agent.config import ConfigError, read_toml

    p = Path(path)
    try:
        data = read_toml(p)
    except ConfigError as err:
        raise RouterConfigError(str(err)) from None
    opts = parse_router_config(data, where=str(p))
    if opts.material is not None and not opts.material.is_absolute():
        opts = opts.model_copy(update={"material": p.resolve().parent / opts.material})
    if opts.material is not None:  # refuse bad material before the router starts
        from agent.security.runtime import SecurityError, router_security

        try:
            router_security(opts.material, opts.id, opts.verify_name)
        except SecurityError as err:
            raise RouterConfigError(f"{p}: router.material: {err}") from None
    return opts


def _links(session: zenoh.Session) -> tuple[set[str], set[str]]:
    info = session.info
    return {str(z) for z in info.routers_zid()}, {str(z) for z in info.peers_zid()}


@dataclass
class RouterState:
    """What a running router reports: its session reopens on roster updates, and the roster
    version whose ACL it runs (None without material)."""

    reopens: int = 0
    roster_version: int | None = None


async def _open(opts: RouterOptions, security=None) -> zenoh.Session:
    try:
        return await asyncio.to_thread(zenoh.open, opts.zenoh_config(security))
    except zenoh.ZError as err:
        first = str(err).split(" at /", 1)[0]
        from agent.transport.session import TransportError

        raise TransportError(f"router {opts.id}: cannot open (listen {opts.listen}, connect "
                             f"{opts.connect}): {first}") from None


async def serve(opts: RouterOptions, stop: asyncio.Event,
                state: RouterState | None = None) -> None:
    """Run the router until ``stop`` is set; logs each change of its router links. With
    fleet material it follows the roster: ``roster.json`` is checked each
    :data:`LINK_POLL_S`, and a newer roster that changes who is active (a revocation, an added
    agent) reopens the session under its ACL (Zenoh reads the ACL when a session opens; every
    link is dropped and the agents' and other routers' retries bring them back, a revoked
    agent's under rules that give it nothing). A reopen that fails is tried again next poll."""
    state = state if state is not None else RouterState()
    watch = None
    if opts.material is not None:
        from agent.security.roster_watch import RosterWatch

        watch = RosterWatch(opts.material, opts.id, opts.verify_name)
        state.roster_version = watch.roster.version
    session: zenoh.Session | None = await _open(opts, None if watch is None else watch.security)
    log.warning("router %s up (zid %s): listening on %s, connecting to %s", opts.id,
                session.info.zid(), ", ".join(opts.listen), ", ".join(opts.connect) or "-")
    last: set[str] | None = None
    pending = None  # settings of a roster update whose reopen has not succeeded yet
    try:
        while not stop.is_set():
            if watch is not None:
                pending = watch.poll() or pending
            if pending is not None:
                if session is not None:
                    await asyncio.to_thread(session.close)
                    session = None
                try:
                    session = await _open(opts, pending)
                except Exception as err:  # noqa: BLE001 - TransportError; keep trying
                    log.error("router %s: reopen failed (tried again): %s", opts.id, err)
                else:
                    pending = None
                    state.reopens += 1
                    state.roster_version = watch.roster.version
                    log.warning("router %s: session reopened with roster version %d's access "
                                "control", opts.id, watch.roster.version)
            if session is not None:
                routers, _ = _links(session)
                if routers != last:
                    log.warning("router %s: linked to %d router(s): %s", opts.id, len(routers),
                                ", ".join(sorted(routers)) or "-")
                    last = routers
            try:
                await asyncio.wait_for(stop.wait(), LINK_POLL_S)
            except TimeoutError:
                pass
    finally:
        if session is not None:
            await asyncio.to_thread(session.close)
        log.warning("router %s stopped", opts.id)


def run_router(opts: RouterOptions) -> int:
    """Run a router until SIGTERM, SIGINT, SIGHUP or its launcher's death; exit status 0."""
    from agent import lifeline

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            loop.add_signal_handler(sig, stop.set)
        lifeline.watch(loop, stop.set)
        await serve(opts, stop)

    asyncio.run(main())
    return 0
