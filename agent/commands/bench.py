"""``magicmap bench NAME [--json] [--record] [ARGS...]``: run a benchmark from ``benchmarks/``.

Benchmarks live in the source tree (``benchmarks/bench_<name>.py``), not in the installed
package, so this command needs an editable install or to be run from a checkout.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path


def _benchmarks_root() -> Path | None:
    here = Path(__file__).resolve()
    for parent in [Path.cwd(), *here.parents]:
        if (parent / "benchmarks" / "common.py").is_file():
            return parent
    return None


def available(root: Path) -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in (root / "benchmarks").glob("bench_*.py"))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures beside the baselines")
    p.add_argument("name", help="benchmark name (bench_<name>.py in benchmarks/)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--record", action="store_true",
                   help="write docs/benchmarks/<name>.md and regenerate docs/BENCHMARKS.md")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    root = _benchmarks_root()
    if root is None:
        print("magicmap bench: benchmarks/ not found; run from a checkout of magicmap",
              file=sys.stderr)
        return 2
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    if args.name not in available(root):
        print(f"magicmap bench: no benchmark {args.name!r}; have: {', '.join(available(root))}",
              file=sys.stderr)
        return 2
    from benchmarks import common

    # argparse's REMAINDER swallows flags written after the name (`bench matcher --json`):
    # take our own flags back out of the benchmark's arguments wherever they stand.
    rest = []
    for arg in args.rest:
        if arg == "--json":
            args.json = True
        elif arg == "--record":
            args.record = True
        else:
            rest.append(arg)
    args.rest = rest
    if args.record and rest:
        print(f"magicmap bench: --record writes docs/BENCHMARKS.md, which holds only runs with "
              f"default arguments (what `make bench` reproduces); drop --record to run "
              f"{args.name} with {' '.join(rest)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"benchmarks.bench_{args.name}")
    result = module.run(list(args.rest))
    if args.json:
        print(json.dumps(result, indent=2, default=common.json_default))
    else:
        print(module.markdown(result))
    if args.record:
        common.record(root, args.name, module.markdown(result), f"magicmap bench {args.name}")
    return 0
