"""``magicmap operator add-constraint``: the paper's HMI input, applied by every agent.

    # submap r2/5 seen from r1/3: 1.0 m ahead, 0.5 m left, turned 10 degrees
    magicmap operator add-constraint --between r1/3 r2/5 --z 1.0,0.5,10 \\
        --config deploy/small/gcs.toml
    # r1/0 is at this surveyed fleet-frame pose (x, y metres; heading degrees)
    magicmap operator add-constraint --fix r1/0 --pose 12.0,4.5,90 --sigma 0.05 --sigma-deg 1 \\
        --config deploy/small/gcs.toml
"""

from __future__ import annotations

import argparse
import sys
import time

from agent.config import ConfigError
from agent.demo.observer import add_connection_args, observer_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("operator", help="operator (HMI) input to the fleet's pose graph")
    what = p.add_subparsers(dest="what", metavar="ACTION", required=True)
    a = what.add_parser("add-constraint", help="add a relative or a fixed-pose constraint")
    kind = a.add_mutually_exclusive_group(required=True)
    kind.add_argument("--between", nargs=2, metavar=("FROM", "TO"),
                      help="two submaps ROBOT/SEQ: TO's origin as seen from FROM's (with --z)")
    kind.add_argument("--fix", metavar="SUBMAP", help="a submap ROBOT/SEQ to pin (with --pose)")
    a.add_argument("--z", help="relative pose x,y,theta_deg of TO in FROM's frame")
    a.add_argument("--pose", help="fleet-frame pose x,y,theta_deg of the fixed submap")
    a.add_argument("--sigma", type=float, default=0.05, help="std. dev. in x and y (m)")
    a.add_argument("--sigma-deg", type=float, default=1.0, help="std. dev. of heading (deg)")
    a.add_argument("--id", help="constraint id (default op-<milliseconds>)")
    a.add_argument("--agent", default="gcs", help="agent to confirm with (default gcs)")
    add_connection_args(a)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gcs_master.operator import (
        OPERATOR,
        fixed_pose_constraint,
        information,
        new_id,
        parse_submap,
        parse_triple,
        relative_constraint,
    )
    from protocol import envelope, keys

    try:
        info = information(args.sigma, args.sigma_deg)
        cid = args.id or new_id()
        if args.between:
            if not args.z:
                raise ValueError("--between needs --z x,y,theta_deg")
            body = relative_constraint(parse_submap(args.between[0]),
                                       parse_submap(args.between[1]),
                                       parse_triple(args.z, "--z"), info, time.time(), cid)
        else:
            if not args.pose:
                raise ValueError("--fix needs --pose x,y,theta_deg")
            body = fixed_pose_constraint(parse_submap(args.fix), parse_triple(args.pose, "--pose"),
                                         info, time.time(), cid)
        obs = observer_from_args(args)
    except (ValueError, ConfigError) as err:
        print(f"magicmap operator: {err}", file=sys.stderr)
        return 2
    key = keys.operator_constraint(obs.fleet, body.id)
    # signed by the operator's identity (a secured fleet refuses operator input from anyone
    # else); the constraint's origin stays "operator"
    sender = obs.signer.agent if obs.signer is not None else OPERATOR
    data = envelope.encode(body, sender=sender, seq=time.time_ns() // 1000, stamp=time.time(),
                           signer=obs.signer)
    with obs:
        deadline = time.monotonic() + 15.0
        while obs.digest(args.agent, compact=True, timeout_s=1.0) is None:
            if time.monotonic() > deadline:  # publish anyway: whoever hears it keeps it
                break
            time.sleep(0.3)  # the session is still reaching the fleet
        obs.put(key, data)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            d = obs.digest(args.agent, timeout_s=2.0)
            if d is not None and key in (d.entries or {}):
                print(f"{body.id}: published and held by {args.agent}")
                return 0
            time.sleep(0.5)
    print(f"magicmap operator: published {body.id}, but {args.agent} has not confirmed it "
          "(resync will deliver it when the agent is reachable)", file=sys.stderr)
    return 1
