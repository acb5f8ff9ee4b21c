"""``magicmap ros2 topics|play``: look at a ROS 2 graph on Zenoh, or play a bag as a live robot.

    magicmap ros2 topics [--connect tcp/localhost:7447] [--domain 0]
    magicmap ros2 play BAG [--connect tcp/localhost:7447] [--speed 1] [--namespace r1]

``topics`` lists the nodes and topics that rmw_zenoh's liveliness tokens announce (what
``ros2 topic list -t`` shows), magicmap's own included. ``play`` publishes a rosbag2 bag's scans,
odometry and laser mount live as an rmw_zenoh robot would (keys, CDR, attachment, tokens),
re-stamped onto the wall clock: an agent with ``sensors.source = "ros2"`` maps it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ros2", help="list a ROS 2 graph on Zenoh, or play a bag as a live robot")
    what = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    t = what.add_parser("topics", help="nodes and topics announced by rmw_zenoh tokens")
    pl = what.add_parser("play", help="publish a bag's scans and odometry live (rmw_zenoh)")
    pl.add_argument("bag", type=Path, help="rosbag2 folder (sqlite3 or MCAP)")
    pl.add_argument("--speed", type=float, default=1.0, help="play speed (default 1)")
    pl.add_argument("--namespace", default="", help="the robot's ROS namespace")
    pl.add_argument("--scan-topic", default="/scan", help="the bag's LaserScan topic")
    pl.add_argument("--odom-topic", default="/odom", help="the bag's Odometry topic")
    for sp in (t, pl):
        sp.add_argument("--connect", action="append", default=None,
                        help="Zenoh endpoint of the ROS router (default tcp/localhost:7447)")
        sp.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
        sp.add_argument("--timeout", type=float, default=3.0, help="seconds to listen (topics)")
    p.set_defaults(func=run)


def graph(session, domain: int, timeout: float) -> list:
    """The parsed liveliness tokens of ``domain`` that answer within ``timeout``; asked again
    while none answer (a session just opened may not have its routes to the router yet)."""
    import time

    from agent.ros2 import liveliness as lv

    end = time.monotonic() + timeout
    out: list = []
    while not out:
        left = end - time.monotonic()
        if left <= 0:
            break
        for reply in session.liveliness().get(f"{lv.ADMIN}/{domain}/**",
                                              timeout=min(left, 1.0)):
            if reply.ok is None:
                continue
            try:
                out.append(lv.parse(str(reply.ok.key_expr)))
            except ValueError:
                continue
        if not out:
            time.sleep(0.2)
    return out


def run(args: argparse.Namespace) -> int:
    from agent.ros2.node import RosNode, open_session

    connect = args.connect or ["tcp/localhost:7447"]
    if args.what == "play" and not (args.bag / "metadata.yaml").is_file():
        print(f"magicmap ros2 play: {args.bag}: not a rosbag2 folder", file=sys.stderr)
        return 2
    session = open_session(connect)
    try:
        if args.what == "topics":
            toks = graph(session, args.domain, args.timeout)
            nodes = sorted({(t.namespace, t.node) for t in toks if t.kind == "NN"})
            topics: dict[tuple[str, str], set[str]] = {}
            for t in toks:
                if t.topic is not None:
                    topics.setdefault((t.topic, t.msgtype or "?"), set()).add(t.kind)
            print(f"{len(nodes)} nodes, {len(topics)} topics on domain {args.domain}")
            for ns, name in nodes:
                print(f"  node {ns.rstrip('/')}/{name}")
            for (topic, msgtype), kinds in sorted(topics.items()):
                who = "+".join(sorted({"pub" if k == "MP" else "sub" for k in kinds}))
                print(f"  {topic} [{msgtype}] {who}")
            return 0
        from agent.ros2.bags import BagReport, BagTopics, read_bag
        from agent.ros2.player import play

        report = BagReport()
        readings = list(read_bag(args.bag, BagTopics(scan=args.scan_topic,
                                                     odom=args.odom_topic), report))
        if not report.ok:
            print(f"magicmap ros2 play: {report.summary()}", file=sys.stderr)
            return 2
        node = RosNode(session, args.domain, args.namespace, "magicmap_player")
        sent = play(node, readings, speed=args.speed)
        print("sent " + ", ".join(f"{k} {v}" for k, v in sent.items()))
        node.close()
        return 0
    finally:
        session.close()
