"""``magicmap agent --config deploy/<host>.toml``: run this host's agent until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse
import sys

from agent.config import ConfigError, load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run one fleet agent (robot or GCS) from its host config")
    p.add_argument("--config", required=True, help="host config (TOML), e.g. deploy/small/r1.toml")
    p.add_argument("--clock-start", type=float, default=None,
                   help="override clock.start_wall (Unix seconds at simulated time 0)")
    p.add_argument("--check", action="store_true",
                   help="validate the config, print it and exit without starting")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    overrides = {}
    if args.clock_start is not None:
        overrides["clock"] = {"start_wall": args.clock_start}
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as err:
        print(f"magicmap agent: bad config\n{err}", file=sys.stderr)
        return 2
    if cfg.faults.file is not None:  # a bad rule file is a config error too: say so up front
        from agent.transport.faults import FaultConfigError, load_fault_plan

        try:
            load_fault_plan(cfg.faults.file)
        except FaultConfigError as err:
            print(f"magicmap agent: bad fault file (faults.file in {args.config})\n{err}",
                  file=sys.stderr)
            return 2
    from agent.security.runtime import AgentSecurity, SecurityError

    try:  # secure by default: no fleet material, no start (unless security.insecure)
        AgentSecurity(cfg.security, cfg.agent.id, cfg.fleet.name, cfg.agent.role,
                      cfg.agent.master)
    except SecurityError as err:
        print(f"magicmap agent: {err}", file=sys.stderr)
        return 2
    if args.check:
        from agent.config import dump_config

        print(dump_config(cfg))
        return 0
    busy = busy_ports(cfg)
    if busy:
        print(f"magicmap agent {cfg.agent.id}: cannot listen ({args.config}):\n{busy}",
              file=sys.stderr)
        return 2
    from agent.runtime import run_agent
    from agent.store import StoreError
    from agent.transport import TransportError

    try:
        return run_agent(cfg)
    except (TransportError, StoreError) as err:
        # a listener taken in the moment since the check above still names its holder
        hint = ("\n  (client mode: is a router running at "
                f"{', '.join(cfg.zenoh.connect)}? `magicmap router --config ...`)"
                if cfg.zenoh.mode == "client" and isinstance(err, TransportError) else "")
        print(f"magicmap agent {cfg.agent.id}: {err}{hint}\n{busy_ports(cfg)}".rstrip(),
              file=sys.stderr)
        return 1


def busy_ports(cfg) -> str:
    """One line per listen endpoint of ``cfg`` (an agent's or a router's config) that another
    process holds, naming it (pid, the agent's config), or '' when every one is free."""
    from agent.port_holders import busy_endpoints

    listen = list(cfg.listen) if hasattr(cfg, "listen") else listen_endpoints(cfg)
    lines = []
    for ep, holder in busy_endpoints(list(listen)):
        who = holder.describe() if holder else "its port is in use (holder not found)"
        lines.append(f"  listen {ep}: {who}")
    return "\n".join(lines)


def listen_endpoints(cfg) -> list[str]:
    """Every TCP endpoint an agent's config listens on: Zenoh's, and its web console's."""
    web = getattr(getattr(cfg, "web", None), "listen", None)
    return [*cfg.zenoh.listen, *([f"tcp/{web}"] if web else [])]
