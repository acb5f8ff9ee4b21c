"""``magicmap keys``: a fleet's identities.

* ``keys new --out DIR --fleet F --master gcs --robot r1 --robot r2 --operator ops``: a CA,
  per agent a TLS certificate (CN = its id) and an Ed25519 signing key, and the signed roster.
* ``keys revoke DIR --agent r2``, ``keys rotate DIR --agent r1``, ``keys add DIR --robot r4``:
  the next roster version (copy ``roster.json``, and a rotated agent's ``.sign``, to the hosts;
  agents pick them up without a restart).
* ``keys show DIR``: the roster and the files.

See ``agent.security.material`` and docs/operations.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_ROLE_FLAGS = (("--robot", "robot"), ("--gcs", "gcs"), ("--master", "master"),
               ("--operator", "operator"), ("--router", "router"))


def _role_args(p: argparse.ArgumentParser) -> None:
    for flag, role in _ROLE_FLAGS:
        p.add_argument(flag, action="append", default=[], metavar="ID", dest=role,
                       help=f"an agent with role {role} (repeat)")
    p.add_argument("--agent", action="append", default=[], metavar="ID[:ROLE]",
                   dest="agent_role", help="an agent and its role (robot, gcs, master, "
                   "operator, router; default robot)")


def _roles(args: argparse.Namespace) -> dict[str, str]:
    roles: dict[str, str] = {}
    for _, role in _ROLE_FLAGS:
        for a in getattr(args, role):
            roles[a] = role
    for spec in args.agent_role:
        a, _, role = spec.partition(":")
        roles[a] = role or "robot"
    return roles


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make and change a fleet's identities (CA, certificates, "
                                    "signing keys, roster)")
    ks = p.add_subparsers(dest="keys_cmd", required=True)
    n = ks.add_parser("new", help="write ca.pem/ca.key, roster.json and per-agent keys")
    n.add_argument("--out", type=Path, required=True, help="folder to write (created)")
    n.add_argument("--fleet", default="magicmap", help="fleet name (default: magicmap)")
    _role_args(n)
    n.add_argument("--san", action="append", default=[], metavar="DNS:name|IP:addr",
                   help="extra subject alternative name in every certificate (repeat)")
    n.add_argument("--days", type=int, default=825, help="certificate lifetime (default 825)")
    n.add_argument("--force", action="store_true", help="replace existing material")
    n.set_defaults(func=run_new)
    for name, helptext in (("revoke", "revoke agents: their later messages are refused"),
                           ("rotate", "give agents new signing keys"),
                           ("add", "add agents to the roster")):
        u = ks.add_parser(name, help=helptext)
        u.add_argument("dir", type=Path, help="the folder `keys new` wrote (with ca.key)")
        if name == "add":
            _role_args(u)
            u.add_argument("--san", action="append", default=[], metavar="DNS:name|IP:addr")
        else:
            u.add_argument("--agent", action="append", required=True, metavar="ID",
                           dest="ids")
        u.set_defaults(func=run_update, what=name)
    s = ks.add_parser("show", help="list the roster and the files in a folder")
    s.add_argument("dir", type=Path)
    s.set_defaults(func=run_show)


def run_new(args: argparse.Namespace) -> int:
    from agent.security.material import KeyMaterialError, new_fleet_material

    roles = _roles(args) or {"gcs": "master"}
    try:
        m = new_fleet_material(args.out, args.fleet, roles, sans=args.san, days=args.days,
                               overwrite=args.force)
    except (ValueError, KeyMaterialError) as err:
        print(f"magicmap keys new: {err}", file=sys.stderr)
        return 2
    print(f"fleet {m.fleet}: {', '.join(f'{a} ({r})' for a, r in m.roles.items())} in {m.root}")
    print(f"  CA certificate (copy to every host): {m.ca_cert}  sha256 {m.ca_sha256[:16]}...")
    print(f"  CA key (keep OFF the fleet; it signs rosters and certificates): {m.ca_key}")
    print(f"  roster, version 1 (copy to every host): {m.roster}")
    for a in m.agents:
        print(f"  {a}: agents/{a}.pem agents/{a}.key agents/{a}.sign (host {a} only)")
    return 0


def run_update(args: argparse.Namespace) -> int:
    from agent.security.material import KeyMaterialError, update_fleet
    from agent.security.roster import RosterError

    try:
        if args.what == "add":
            roster = update_fleet(args.dir, add=_roles(args), sans=args.san)
        elif args.what == "revoke":
            roster = update_fleet(args.dir, revoke=args.ids)
        else:
            roster = update_fleet(args.dir, rotate=args.ids)
    except (ValueError, KeyMaterialError, RosterError) as err:
        print(f"magicmap keys {args.what}: {err}", file=sys.stderr)
        return 2
    print(f"roster version {roster.version}: {len(roster.active())} active agents "
          f"({', '.join(roster.active())}); copy {args.dir / 'roster.json'} to every host")
    if args.what == "rotate":
        print(f"  and agents/<id>.sign to {', '.join(args.ids)}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from agent.security.material import KeyMaterialError, load_fleet_roster, load_manifest
    from agent.security.roster import RosterError

    try:
        m = load_manifest(args.dir)
        roster = load_fleet_roster(args.dir)
    except (KeyMaterialError, RosterError) as err:
        print(f"magicmap keys show: {err}", file=sys.stderr)
        return 2
    print(f"fleet {m.fleet}, roster version {roster.version}, CA sha256 {m.ca_sha256}")
    for a, mem in sorted(roster.members.items()):
        state = "REVOKED" if mem.revoked else f"{len(mem.retired)} retired keys"
        print(f"  {a:16s} {mem.role:9s} {mem.key.hex()[:16]}...  {state}")
    for rel in [m.ca_cert, m.ca_key, m.roster, *(f for d in m.files.values()
                                                 for f in d.values())]:
        p = m.path(rel)
        state = f"{p.stat().st_mode & 0o777:o}" if p.exists() else "MISSING"
        print(f"  {rel:32s} {state}")
    return 0
