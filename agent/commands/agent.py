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
    from agent.runtime import run_agent

    return run_agent(cfg)
