"""The agent's transport and resync built from its config (docs/agent.md, "Configuration")."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from agent.clock import Clock
from agent.config import AgentConfig


def make_transport(cfg: AgentConfig, security: Any, clock: Clock):
    """The agent's :class:`~agent.transport.Transport`: Zenoh settings, send budget, fault
    plan (``[faults] file``) and, through ``security``, Zenoh mTLS and the deny-by-default ACL."""
    from agent.transport import Transport, TransportOptions

    faults = None
    if cfg.faults.file is not None:
        from agent.transport.faults import load_fault_plan

        faults = load_fault_plan(cfg.faults.file)
    z = cfg.zenoh
    opts = TransportOptions(mode=z.mode, listen=list(z.listen), connect=list(z.connect),
                            multicast_scouting=z.multicast_scouting,
                            lease_s=z.lease_s, rejoin_gap_s=z.rejoin_gap_s,
                            shared_memory=z.shared_memory,
                            budget_bps=cfg.budget.bps, burst_bits=cfg.budget.burst_bits,
                            shared_link=cfg.budget.shared_link,
                            frame_linger_s=cfg.budget.frame_linger_s,
                            frame_zstd=cfg.budget.frame_zstd)
    opts = security.transport_options(opts)
    return Transport(opts, fleet=cfg.fleet.name, agent_id=cfg.agent.id, clock=clock,
                     faults=faults, signer=lambda: security.signer)


def make_resync(cfg: AgentConfig, transport: Any, store: Any, clock: Clock,
                on_item: Callable[[str, bytes], Any], security: Any):
    """The agent's :class:`~agent.transport.resync.Resync`, feeding ``on_item``; its digests
    are signed and checked against the roster through ``security``."""
    from agent.transport.resync import Resync, ResyncOptions

    opts = ResyncOptions(period_s=cfg.resync.period_s, timeout_s=cfg.resync.timeout_s,
                         fetch_retries=cfg.resync.fetch_retries)
    return Resync(transport=transport, store=store, fleet=cfg.fleet.name,
                  agent_id=cfg.agent.id, clock=clock, on_item=on_item, options=opts,
                  signer=security.signer, open_digest=security.decode_resync)
