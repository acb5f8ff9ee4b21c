"""``magicmap convert LOG.clf.gz --to-rosbag2 OUT [--storage mcap|sqlite3]``.

Writes a CARMEN log as a rosbag2 bag (``/scan``, ``/odom``, ``/tf_static``), so that the shared
logs can be tried the way a ROS 2 robot's recording would be: ``magicmap replay OUT``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="write a CARMEN log as a rosbag2 bag")
    p.add_argument("log", type=Path, help="CARMEN log (.clf or .clf.gz)")
    p.add_argument("--to-rosbag2", dest="out", type=Path, required=True,
                   help="bag folder to create (must not exist)")
    p.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap",
                   help="rosbag2 storage plugin (default mcap)")
    p.add_argument("--duration", type=float, default=None,
                   help="convert only the first S seconds of the log")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from agent.io.carmen import CarmenReport, read_carmen
    from agent.ros2.bags import write_bag

    if not args.log.is_file():
        print(f"magicmap convert: {args.log}: no such file", file=sys.stderr)
        return 2
    if args.out.exists():
        print(f"magicmap convert: {args.out} exists; choose a new folder", file=sys.stderr)
        return 2
    report = CarmenReport()
    t0 = time.perf_counter()
    readings = read_carmen(args.log, report)
    if args.duration is not None:
        readings = _first_seconds(readings, args.duration)
    counts = write_bag(readings, args.out, storage=args.storage)
    if not report.ok:
        print(f"magicmap convert: {report.summary()}", file=sys.stderr)
    print(f"wrote {args.out} ({args.storage}): "
          + ", ".join(f"{k} {v}" for k, v in counts.items())
          + f" in {time.perf_counter() - t0:.1f} s")
    return 0 if report.ok else 1


def _first_seconds(readings, duration: float):
    """The readings stamped before the first one's stamp + ``duration`` (as replay cuts)."""
    first = None
    for r in readings:
        first = r.stamp if first is None else first
        if r.stamp >= first + duration:
            return
        yield r
