"""``magicmap router --config deploy/routers/router-a.toml``: a Zenoh router joining sites."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router that joins the agents of several "
                       "networks (sites, the GCS) until SIGTERM/SIGINT")
    p.add_argument("--config", required=True,
                   help="router config (TOML with a [router] section), e.g. "
                        "deploy/routers/router-a.toml")
    p.add_argument("--check", action="store_true", help="validate the config and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.commands.agent import busy_ports
    from agent.transport.router import RouterConfigError, load_router_config, run_router

    try:
        opts = load_router_config(args.config)
    except RouterConfigError as err:
        print(f"magicmap router: bad config\n{err}", file=sys.stderr)
        return 2
    if args.check:
        print(opts.model_dump_json(indent=2))
        return 0
    busy = busy_ports(opts)
    if busy:
        print(f"magicmap router {opts.id}: cannot listen ({args.config}):\n{busy}",
              file=sys.stderr)
        return 2
    from agent.transport import TransportError

    try:
        return run_router(opts)
    except TransportError as err:
        print(f"magicmap router: {err}\n{busy_ports(opts)}".rstrip(), file=sys.stderr)
        return 1
