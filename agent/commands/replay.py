"""``magicmap replay LOG|BAG [--relations FILE] [--robots N] [--out DIR] [--json] [--profile P]``.

Runs the whole mapping pipeline (front-end, pose graph, loop closure with the matcher,
optimiser, map builder) offline on a CARMEN log or a rosbag2 bag folder (sqlite3 or MCAP;
``--scan-topic``, ``--odom-topic``, ``--tf-topic`` choose its topics), as one robot or split
into N robots that start in unknown frames. Writes the map (PNG, PGM + YAML) and the optimised
trajectory (one line per scan), and with ``--relations`` scores it with the Kümmerle relations
metric.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="map a CARMEN log or rosbag2 bag end to end and score it")
    p.add_argument("log", type=Path, help="CARMEN log (.clf or .clf.gz) or rosbag2 bag folder")
    p.add_argument("--relations", type=Path, default=None,
                   help="Kümmerle relations file: report the relations error")
    p.add_argument("--robots", type=int, default=1,
                   help="split the log into N robots starting in unknown frames (default 1)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder for map.png, map.pgm/.yaml, trajectory.txt")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--profile", default="carmen", help="parameter profile (default carmen)")
    p.add_argument("--duration", type=float, default=None,
                   help="replay only the first S seconds of the log")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--scan-topic", default="/scan", help="bag: sensor_msgs/LaserScan topic")
    p.add_argument("--odom-topic", default="/odom", help="bag: nav_msgs/Odometry topic")
    p.add_argument("--tf-topic", default="/tf_static",
                   help="bag: tf2_msgs/TFMessage topic with base_link -> laser")
    p.set_defaults(func=run)


class _Progress:
    """A one-line progress bar of scans processed, redrawn at most 4 times a second."""

    def __init__(self, stream=None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.last = 0.0
        self.start = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < 0.25:
            return
        self.last = now
        width = 30
        fill = int(width * done / max(total, 1))
        rate = done / max(now - self.start, 1e-9)
        self.stream.write(f"\rreplay [{'#' * fill}{'.' * (width - fill)}] {done}/{total} scans "
                          f"{rate:.0f}/s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def run(args: argparse.Namespace) -> int:
    from agent.replay.carmen_replay import replay_carmen, score
    from agent.replay.profile import load_profile
    from agent.ros2.replay import is_bag

    bag = is_bag(args.log)
    if not (bag or args.log.is_file()):
        print(f"magicmap replay: {args.log}: no such file or rosbag2 folder", file=sys.stderr)
        return 2
    if args.relations is not None and not args.relations.is_file():
        print(f"magicmap replay: {args.relations}: no such file", file=sys.stderr)
        return 2
    try:
        profile = load_profile(args.profile)
    except ValueError as exc:
        print(f"magicmap replay: {exc}", file=sys.stderr)
        return 2
    start, cpu0 = time.perf_counter(), time.process_time()
    try:
        progress = None if args.no_progress else _Progress()
        if bag:
            from agent.ros2.bags import BagTopics
            from agent.ros2.replay import replay_bag

            topics = BagTopics(scan=args.scan_topic, odom=args.odom_topic,
                               tf_static=args.tf_topic)
            rep = replay_bag(args.log, topics, robots=args.robots, profile=profile,
                             duration=args.duration, progress=progress)
        else:
            rep = replay_carmen(args.log, robots=args.robots, profile=profile,
                                duration=args.duration, progress=progress)
    except ValueError as exc:
        print(f"magicmap replay: {exc}", file=sys.stderr)
        return 2
    res = rep.result
    figures: dict = {
        "trans_err_mean": None, "trans_err_std": None,
        "rot_err_mean_deg": None, "rot_err_std_deg": None,
        "data_s": round(rep.data_s, 3), "wall_s": None,
        "scans": res.scans, "submaps": len(res.submaps), "loop_closures": res.loop_closures,
    }
    if args.relations is not None:
        try:
            err = score(rep, args.relations)
        except ValueError as exc:
            print(f"magicmap replay: {exc}", file=sys.stderr)
            return 2
        figures.update(trans_err_mean=err.trans_mean, trans_err_std=err.trans_std,
                       rot_err_mean_deg=err.rot_mean_deg, rot_err_std_deg=err.rot_std_deg,
                       relations=err.n, relations_unmatched=err.unmatched)
    figures.update(inter_robot_closures=res.inter_robot, robots=args.robots,
                   joined=len(res.components) == 1, components=res.components,
                   match_tries=res.match_tries, rejections=res.rejections,
                   stage_s={k: round(v, 2) for k, v in res.seconds.items()},
                   odometry_offset_s={r: c[-1][1] for r, c in res.odometry_offsets.items()
                                      if c},
                   profile=profile.name)
    if args.out is not None:
        from agent.replay.outputs import write_map, write_trajectory

        args.out.mkdir(parents=True, exist_ok=True)
        write_trajectory(res, args.out / "trajectory.txt")
        write_map(res, args.out, use_gpu=True)
    figures["wall_s"] = round(time.perf_counter() - start, 2)
    figures["cpu_s"] = round(time.process_time() - cpu0, 2)
    figures["log"] = str(args.log)
    figures["load_avg"] = round(os.getloadavg()[0], 1)
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"{args.log.name}: {res.scans} scans ({rep.data_s:.0f} s of data), "
              f"{len(res.submaps)} submaps, {res.loop_closures} loop closures "
              f"({res.inter_robot} between robots), robots joined: {figures['joined']}")
        for robot, offset in figures["odometry_offset_s"].items():
            print(f"{robot}: odometry stamped {offset:+.3f} s against the laser, re-stamped")
        if args.relations is not None:
            print(f"relations: {err.summary()}")
        print(f"wall {figures['wall_s']} s ({rep.data_s / figures['wall_s']:.1f}x real time)")
        if args.out is not None:
            print(f"wrote {args.out}/map.png, map.pgm, map.yaml, trajectory.txt")
    return 0
