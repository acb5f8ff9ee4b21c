"""Small fleets of real agent processes for the hostile, auth and load tests.

Agents are started with the runtime's own launcher (``agent.demo.launcher.Fleet``) from host
configs written here, on loopback TCP (or inside a namespace lab), with a unique fleet name and
multicast scouting off so that runs side by side never meet.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np

from agent.config import dump_config, parse_config
from agent.store import Store
from protocol import envelope, keys
from protocol.examples import example_submap
from protocol.messages import Constraint, SubmapGrid, SubmapMeta, constraint_id
from protocol.submap import Submap, SubmapId


def unique_fleet(tag: str = "t") -> str:
    return tag + uuid.uuid4().hex[:10]


def seed_items(fleet: str, robot: str = "r1", n: int = 3) -> list[tuple[str, int, bytes]]:
    """``(key, revision, payload)`` of a small valid map: n closed submaps of ``robot`` chained by
    odometry, with a GPS prior on the first (what a store holds after a short run)."""
    base = example_submap()
    out = []
    seq = 0
    info = ((400.0, 0.0, 0.0), (0.0, 400.0, 0.0), (0.0, 0.0, 2500.0))
    for i in range(n):
        sm = Submap(id=SubmapId(robot, i), resolution=base.resolution, origin=base.origin,
                    occupancy=np.roll(base.occupancy, i, axis=1), vertical=base.vertical,
                    stamp=10.0 * i + 5.0, closed=True, revision=2)
        for body in (SubmapMeta.from_submap(sm, opened=10.0 * i), SubmapGrid.from_submap(sm)):
            seq += 1
            data = envelope.encode(body, robot, seq, 10.0 * i + 5.0)
            out.append((envelope.key_for(fleet, body), body.revision, data))
        if i:
            a, b = SubmapId(robot, i - 1), SubmapId(robot, i)
            body = Constraint(id=constraint_id("odometry", a, b), kind="odometry", frm=a, to=b,
                              z=(4.0, 0.1 * i, 0.02), information=info, stamp=10.0 * i,
                              origin=robot)
        else:
            a = SubmapId(robot, 0)
            body = Constraint(id=constraint_id("gps", a), kind="gps", frm=a, z=(1.0, 2.0, 0.1),
                              information=((25.0, 0.0, 0.0), (0.0, 25.0, 0.0), (0.0, 0.0, 100.0)),
                              stamp=1.0, origin=robot)
        seq += 1
        out.append((envelope.key_for(fleet, body), body.revision,
                    envelope.encode(body, robot, seq, 10.0 * i)))
    return out


def write_store(path: Path, items: list[tuple[str, int, bytes]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with Store(path) as st:
        st.put_many(items)


def host_config(folder: Path, fleet: str, agent: str, listen: str, connect: list[str], *,
                role: str = "gcs", master: bool = False, sensors: dict | None = None,
                clock: dict | None = None, cycle: dict | None = None,
                budget_bps: float = 10_000.0, extra: dict | None = None) -> Path:
    """Write and validate one host config; returns its path."""
    data = {
        "fleet": {"name": fleet},
        "agent": {"id": agent, "role": role, "master": master},
        "sensors": sensors or {"source": "none"},
        "zenoh": {"mode": "peer", "listen": [listen], "connect": connect,
                  "multicast_scouting": False},
        "budget": {"bps": budget_bps},
        "store": {"path": str(folder / f"{agent}.sqlite")},
        "clock": clock or {"kind": "real"},
        "cycle": {"matcher": False, **(cycle or {})},
        "security": {"insecure": True},
        **(extra or {}),
    }
    cfg = parse_config(data, where=agent)
    p = folder / f"{agent}.toml"
    p.write_text(dump_config(cfg))
    return p


def wait_for(pred, timeout_s: float, step_s: float = 0.25):
    """Poll ``pred`` until it returns a truthy value or ``timeout_s`` passes; returns it."""
    end = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v or time.monotonic() >= end:
            return v
        time.sleep(step_s)


def item_prefixes(fleet: str) -> str:
    return keys.fleet_prefix(fleet)
