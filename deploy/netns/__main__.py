"""``python -m deploy.netns cleanup [--all]`` / ``python -m deploy.netns list``."""

from __future__ import annotations

import argparse
import sys

from deploy.netns.lab import NAME_ROOT, available, cleanup_leftovers, list_namespaces


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.netns",
                                 description="manage magicmap test network namespaces")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cleanup", help="delete namespaces of labs whose process has died")
    c.add_argument("--all", action="store_true", help="also labs of live processes")
    sub.add_parser("list", help="list lab namespaces")
    sub.add_parser("check", help="say whether this machine can build a lab")
    args = ap.parse_args(argv)
    if args.cmd == "check":
        ok, why = available()
        print("netns lab: available" if ok else f"netns lab: unavailable: {why}")
        return 0 if ok else 1
    if args.cmd == "list":
        for ns in list_namespaces():
            if ns.startswith(NAME_ROOT + "-"):
                print(ns)
        return 0
    gone = cleanup_leftovers(all_labs=args.all)
    print(f"deleted {len(gone)} namespace(s)" + (": " + " ".join(gone) if gone else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
