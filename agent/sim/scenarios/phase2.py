"""``phase2``: a 200 m x 160 m showground like MAGIC 2010's Phase 2, for seven robots.

Six horse-stable blocks (36 m x 11 m, a 3 m aisle between two rows of ten 3.6 m stalls with
90 cm doors: GPS-denied, self-similar) stand among open yards crossed by roads. The yards hold
trucks, horse floats, posts and fence runs placed from the seed, loading ramps and rough ground on
the roads, generators that disturb the compass, and moving people, a horse and a car. The robots
leave a common start line and each works through two stable blocks and a yard; every block is
visited by two robots, so the fleet's maps overlap.
"""

from __future__ import annotations

import numpy as np

from agent.sim.movers import Mover
from agent.sim.routes import Roadmap
from agent.sim.scenario import DOOR, RobotSpec, Scenario, WorldBuilder

SUMMARY = __doc__.splitlines()[0].split(": ", 1)[-1]
"""One line for listings (the docstring's first line without the name)."""

BLOCK_X = (40.0, 100.0, 160.0)
BLOCK_Y = (50.0, 115.0)
ROAD_X = (10.0, 70.0, 130.0, 190.0)
ROAD_Y = (20.0, 82.5, 145.0)
STALLS = 10
STALL_W = 3.6


def _stable(b: WorldBuilder, r: Roadmap, name: str, cx: float, cy: float,
            rng: np.random.Generator) -> None:
    """One stable block with its aisle and stall nodes (``<name>.w``, ``.e``, ``.n3``, ...)."""
    x0, x1 = cx - STALLS * STALL_W / 2, cx + STALLS * STALL_W / 2
    b.rect(x0, cy - 5.5, x1, cy + 5.5, doors={"w": [(cy, 2.4)], "e": [(cy, 2.4)]},
           indoor=True)
    centres = [x0 + STALL_W * (k + 0.5) for k in range(STALLS)]
    for side in (1.5, -1.5):
        b.wall(x0, cy + side, x1, cy + side, gaps=[(c - x0, DOOR) for c in centres])
    for k in range(1, STALLS):
        x = x0 + STALL_W * k
        b.wall(x, cy + 1.5, x, cy + 5.5)
        b.wall(x, cy - 5.5, x, cy - 1.5)
    prev = r.node(f"{name}.w", x0 - 1.5, cy)
    for k, c in enumerate(centres):
        a = r.node(f"{name}.a{k}", c, cy)
        r.edge(prev, a)
        prev = a
        for tag, dy in (("n", 3.5), ("s", -3.5)):
            r.node(f"{name}.{tag}{k}", c, cy + dy)
            r.edge(a, f"{name}.{tag}{k}")
            if rng.random() < 0.4:                        # a hay bale in the stall's corner
                side = 1 if dy > 0 else -1
                b.box(c + rng.choice([-1.1, 1.1]), cy + side * 4.9, 0.8, 0.5)
    r.node(f"{name}.e", x1 + 1.5, cy)
    r.edge(prev, f"{name}.e")


def build(seed: int = 0) -> Scenario:
    rng = np.random.default_rng([seed, 2010])
    b = WorldBuilder(200.0, 160.0, seed=seed)
    r = Roadmap()
    b.rect(0.5, 0.5, 199.5, 159.5)
    blocks = {}
    for j, cy in enumerate(BLOCK_Y):
        for i, cx in enumerate(BLOCK_X):
            name = f"b{j * 3 + i}"
            blocks[name] = (cx, cy)
            _stable(b, r, name, cx, cy, rng)
    # Road grid: vertical roads pass every block's row, horizontal roads between the rows.
    ys = sorted({*ROAD_Y, *BLOCK_Y})
    xs = sorted({*ROAD_X, *BLOCK_X})
    for x in ROAD_X:
        for y in ys:
            r.node(f"v{x:g}_{y:g}", x, y)
        r.edge(*[f"v{x:g}_{y:g}" for y in ys])
    for y in ROAD_Y:
        for x in xs:
            if x not in ROAD_X:
                r.node(f"v{x:g}_{y:g}", x, y)
        r.edge(*[f"v{x:g}_{y:g}" for x in xs])
    for name, (cx, cy) in blocks.items():
        r.edge(f"v{cx - 30:g}_{cy:g}", f"{name}.w")
        r.edge(f"{name}.e", f"v{cx + 30:g}_{cy:g}")
    # Yard loops in the middle and north bands.
    for tag, y in (("m", 70.0), ("m2", 97.0), ("n", 132.0)):
        names = []
        for x in BLOCK_X:
            names.append(r.node(f"y{tag}_{x:g}", x, y))
        r.edge(*names)
        road_y = 82.5 if tag != "n" else 145.0
        for x in BLOCK_X:
            r.edge(f"y{tag}_{x:g}", f"v{x:g}_{road_y:g}")
    # Start line in the south yard.
    starts = [r.node(f"start{k + 1}", 76.0 + 8.0 * k, 10.0) for k in range(7)]
    r.edge(*starts)
    r.edge("start4", "v100_20")
    r.edge("start1", "v70_20")
    r.edge("start7", "v130_20")

    # Movers walk beside the robots' lanes, not on them (robots and movers do not plan around
    # each other; crossings are brief); their lanes are kept clear of clutter too.
    movers = [
        Mover("person_aisle_b1", ((84.0, 50.9), (116.0, 50.9)), speed=0.5),
        Mover("person_yard", ((40.0, 71.0), (100.0, 71.0)), speed=0.8, start_delay=20.0),
        Mover("horse", ((150.0, 133.0), (180.0, 133.0)), speed=0.6, length=2.2, width=0.7),
        Mover("car", ((10.0, 146.6), (190.0, 146.6)), speed=2.5, length=4.4, width=1.8),
        Mover("person_aisle_b4", ((116.0, 115.9), (84.0, 115.9)), speed=0.4,
              start_delay=60.0),
    ]
    lanes = np.array([[*m.path[0], *m.path[-1]] for m in movers])
    b.keep_out = np.vstack([r.legs(), lanes])
    # Clutter from the seed: trucks, floats, posts, fence runs, all clear of the road map.
    placed = 0
    while placed < 130:
        x, y = rng.uniform(5, 195), rng.uniform(5, 155)
        kind = rng.random()
        if any(abs(x - cx) < 23 and abs(y - cy) < 10 for cx, cy in blocks.values()):
            continue
        if kind < 0.35:
            ok = b.box_if_clear(x, y, 6.5, 2.4, rng.uniform(-np.pi, np.pi), margin=1.5)
        elif kind < 0.6:
            ok = b.box_if_clear(x, y, 4.0, 2.0, rng.uniform(-np.pi, np.pi), margin=1.5)
        elif kind < 0.85:
            ok = b.box_if_clear(x, y, 0.3, 0.3, 0.0, margin=1.2)
        else:
            a = rng.uniform(-np.pi, np.pi)
            length = rng.uniform(8, 25)
            ok = b.wall_if_clear(x, y, x + length * np.cos(a), y + length * np.sin(a),
                                 margin=1.5)
        placed += ok
    b.box(100.0, 4.0, 2.0, 1.2)                          # generator by the start line
    b.magnetic(100.0, 4.0, 10.0, 40.0)
    b.box(165.0, 140.0, 2.0, 1.2)
    b.magnetic(165.0, 140.0, 8.0, 30.0)
    b.ramp(68.0, 26.0, 72.0, 32.0, 0.8, axis=1)
    b.ramp(112.0, 80.5, 118.0, 84.5, 0.5, axis=0)
    b.rough_ground(85.0, 66.0, 115.0, 74.0, 0.08)
    b.rough_ground(30.0, 93.0, 50.0, 101.0, 0.1)
    b.rough_ground(8.0, 60.0, 12.0, 75.0, 0.06)
    world = b.build()

    def tour(block: str, stalls: list[str], reverse: bool = False) -> list[str]:
        ends = [f"{block}.e", f"{block}.w"] if reverse else [f"{block}.w", f"{block}.e"]
        return [ends[0], *(f"{block}.{s}" for s in stalls), ends[1]]

    robots = [
        RobotSpec("r1", ["start1", *tour("b0", ["n2", "s5", "n8"]), "ym_40",
                         *tour("b3", ["s1", "n6"], reverse=True)]),
        RobotSpec("r2", ["start2", *tour("b1", ["s2", "n4", "s7"]), "ym_100",
                         *tour("b4", ["n3", "s8"])]),
        RobotSpec("r3", ["start3", *tour("b2", ["n1", "s6"], reverse=True), "ym2_160",
                         *tour("b5", ["s3", "n7"])]),
        RobotSpec("r4", ["start4", "v70_82.5", *tour("b3", ["n2", "s4", "n9"]),
                         "yn_100", *tour("b4", ["s5", "n1"], reverse=True)]),
        RobotSpec("r5", ["start5", "ym_40", "ym_160", "ym2_160", "ym2_40",
                         *tour("b1", ["n6", "s0"], reverse=True)]),
        RobotSpec("r6", ["start6", "v190_82.5", *tour("b5", ["n4", "s9"], reverse=True),
                         "ym2_100", *tour("b2", ["s3", "n8"])]),
        RobotSpec("r7", ["start7", "v130_82.5", *tour("b4", ["n0", "s6"], reverse=True),
                         "yn_40", *tour("b0", ["s3", "n7"], reverse=True)]),
    ]
    for k, spec in enumerate(robots):
        spec.start_delay = 2.0 * k
        spec.start_heading = np.pi / 2
    return Scenario(name="phase2", description=SUMMARY, world=world, roadmap=r,
                    robots=robots, movers=movers, datum=(280600.0, 6131800.0), seed=seed)
