"""``make bench``: run every benchmark and rewrite docs/BENCHMARKS.md."""

from __future__ import annotations

import sys
import traceback

from agent.cli import main as cli_main
from agent.commands.bench import _benchmarks_root, available


def main() -> int:
    root = _benchmarks_root()
    assert root is not None
    failed = []
    for name in available(root):
        print(f"== bench {name}", flush=True)
        try:
            if cli_main(["bench", name, "--record"]) != 0:
                failed.append(name)
        except Exception:  # noqa: BLE001 - one broken benchmark must not hide the others
            traceback.print_exc()
            failed.append(name)
    if failed:
        print(f"failed benchmarks: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
