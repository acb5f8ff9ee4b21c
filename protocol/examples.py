"""One valid message of every kind (and every constraint kind), with the key it belongs under.

Used by the protocol tests and fuzzers as seeds, by ``magicmap doctor`` to check that this
build encodes and decodes its own protocol, and by ``docs/protocol.md`` as worked examples.
"""

from __future__ import annotations

import numpy as np

from protocol import keys
from protocol.digest import Digest
from protocol.envelope import key_for
from protocol.messages import (
    Constraint,
    ConstraintSwitch,
    Lockdown,
    Message,
    RobotPose,
    SubmapGrid,
    SubmapMeta,
    constraint_id,
)
from protocol.submap import UNKNOWN, Submap, SubmapId

FLEET = "demo"


def example_submap(width: int = 48, height: int = 32, seed: int = 0) -> Submap:
    """A small submap with free space, a wall and some vertical cost (deterministic)."""
    rng = np.random.default_rng(seed)
    occupancy = np.full((height, width), UNKNOWN, dtype=np.uint8)
    occupancy[4:-4, 4:-4] = rng.integers(0, 60, size=(height - 8, width - 8), dtype=np.uint8)
    occupancy[height // 2, 4:-4] = 250
    vertical = np.zeros((height, width), dtype=np.uint8)
    vertical[:, : width // 4] = rng.integers(0, 255, size=(height, width // 4), dtype=np.uint8)
    return Submap(id=SubmapId("r1", 3), resolution=0.1, origin=(-2.4, -1.6),
                  occupancy=occupancy, vertical=vertical, stamp=105.25, closed=True, revision=4)


def example_messages(fleet: str = FLEET) -> list[Message]:
    """Every body model, and every constraint kind (binary and unary); digests list keys of
    ``fleet``."""
    sm = example_submap()
    a, b, c = SubmapId("r1", 3), SubmapId("r1", 4), SubmapId("r2", 9)
    info = ((400.0, 12.0, 0.0), (12.0, 300.0, 1.0), (0.0, 1.0, 2500.0))
    digest_entries = {
        keys.submap_meta(fleet, "r1", 3): 4,
        keys.submap_grid(fleet, "r1", 3): 4,
        keys.lockdown(fleet, "r1", 3): 2,
    }
    return [
        SubmapMeta.from_submap(sm, opened=100.0),
        SubmapGrid.from_submap(sm),
        Constraint(id=constraint_id("odometry", a, b), kind="odometry", frm=a, to=b,
                   z=(4.02, -0.11, 0.05), information=info, stamp=105.3, origin="r1"),
        Constraint(id=constraint_id("match", a, c), kind="match", frm=a, to=c,
                   z=(-1.5, 7.25, -2.9), information=info, stamp=131.0, origin="gcs",
                   revision=1, score=0.82),
        Constraint(id=constraint_id("gps", a), kind="gps", frm=a, z=(512.3, -88.1, 1.2),
                   information=((0.04, 0.0, 0.0), (0.0, 0.04, 0.0), (0.0, 0.0, 0.0)),
                   stamp=105.0, origin="r1"),
        Constraint(id="op-17", kind="operator", frm=c, z=(20.0, 5.0, 0.0),
                   information=((1e4, 0.0, 0.0), (0.0, 1e4, 0.0), (0.0, 0.0, 1e3)),
                   stamp=200.0, origin="gcs", revision=2, active=False),
        RobotPose(robot="r2", submap_seq=9, pose=(1.0, 2.0, 3.0), stamp=140.5,
                  global_pose=(300.0, -20.0, 1.5)),
        RobotPose(robot="r1", submap_seq=4, pose=(0.0, 0.0, 0.0), stamp=141.0),
        Lockdown(robot="r1", seq=3, pose=(510.0, -87.0, 1.21), epoch=2, stamp=150.0),
        ConstraintSwitch(constraint=constraint_id("match", a, c), enabled=False,
                         revision=1797763578827, stamp=151.0),
        Digest.of("gcs", 160.0, digest_entries, prefix=keys.fleet_prefix(fleet)),
        Digest.of("r2", 161.0, digest_entries, compact=True),
    ]


def example_keyed(fleet: str = FLEET) -> list[tuple[str, Message]]:
    """``(key, message)`` for every example: where each is published."""
    return [(key_for(fleet, m), m) for m in example_messages(fleet)]


__all__ = ["FLEET", "example_submap", "example_messages", "example_keyed"]
