"""The ``magicmap`` command line.

Each subcommand lives in its own module under ``agent/commands/`` and exposes
``register(subparsers)``, which adds a parser whose ``func`` default takes the parsed arguments
and returns an exit code. New commands need no edit here.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

import agent.commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="magicmap", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(agent.commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"agent.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    return int(func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
