"""``magicmap keys new --out DIR --fleet F --agent gcs --agent r1 ...``: a fleet's secrets.

Writes the HMAC fleet key, a private CA, and a TLS certificate, key and Zenoh password per agent
(see ``agent.security.material``). ``magicmap keys show DIR`` prints what a folder holds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make a fleet's HMAC key and TLS material")
    ks = p.add_subparsers(dest="keys_cmd", required=True)
    n = ks.add_parser("new", help="write fleet.key, ca.pem/ca.key and per-agent certificates")
    n.add_argument("--out", type=Path, required=True, help="folder to write (created)")
    n.add_argument("--fleet", default="magicmap", help="fleet name (default: magicmap)")
    n.add_argument("--agent", action="append", default=[], metavar="ID",
                   help="an agent id to issue a certificate and password for (repeat)")
    n.add_argument("--san", action="append", default=[], metavar="DNS:name|IP:addr",
                   help="extra subject alternative name in every certificate (repeat)")
    n.add_argument("--days", type=int, default=825, help="certificate lifetime (default 825)")
    n.add_argument("--force", action="store_true", help="replace existing material")
    n.set_defaults(func=run_new)
    s = ks.add_parser("show", help="list the material in a folder")
    s.add_argument("dir", type=Path)
    s.set_defaults(func=run_show)


def run_new(args: argparse.Namespace) -> int:
    from agent.security.material import KeyMaterialError, new_fleet_material

    agents = args.agent or ["gcs"]
    try:
        m = new_fleet_material(args.out, args.fleet, agents, sans=args.san, days=args.days,
                               overwrite=args.force)
    except (ValueError, KeyMaterialError) as err:
        print(f"magicmap keys new: {err}", file=sys.stderr)
        return 2
    print(f"fleet {m.fleet}: material for {', '.join(m.agents)} in {m.root}")
    print(f"  fleet key (HMAC-SHA256, keep secret, copy to every host): {m.fleet_key}")
    print(f"  CA certificate (copy to every host): {m.ca_cert}  sha256 {m.ca_sha256[:16]}...")
    print(f"  CA key (keep OFF the robots; only for issuing new hosts): {m.ca_key}")
    for a in m.agents:
        print(f"  {a}: {m.certs[a]} {m.keys[a]} {m.passwords[a]}")
    print(f"  Zenoh user dictionary (every listening host): {m.users}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from agent.security.material import KeyMaterialError, load_manifest

    try:
        m = load_manifest(args.dir)
    except KeyMaterialError as err:
        print(f"magicmap keys show: {err}", file=sys.stderr)
        return 2
    print(f"fleet {m.fleet}, agents {', '.join(m.agents)}, CA sha256 {m.ca_sha256}")
    for rel in [m.fleet_key, m.ca_cert, m.ca_key, m.users, *m.certs.values(), *m.keys.values(),
                *m.passwords.values()]:
        p = m.path(rel)
        state = f"{p.stat().st_mode & 0o777:o}" if p.exists() else "MISSING"
        print(f"  {rel:32s} {state}")
    return 0
