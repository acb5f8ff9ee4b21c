"""``urban500``: 500 m x 500 m of urban blocks, for scale (eight robots, long street routes).

Streets 12 m wide every 60 m; each 48 m block holds one to four buildings with irregular
setbacks (from the seed), or is a park with trees. Buildings shade the GPS (fewer satellites,
higher HDOP, more multipath near facades). Cars drive the streets. The robots drive long loops
that share streets with their neighbours, so maps join along them.
"""

from __future__ import annotations

import numpy as np

from agent.sim.movers import Mover
from agent.sim.routes import Roadmap
from agent.sim.scenario import RobotSpec, Scenario, WorldBuilder

SUMMARY = __doc__.splitlines()[0].split(": ", 1)[-1]
"""One line for listings (the docstring's first line without the name)."""

STREETS = tuple(10.0 + 60.0 * i for i in range(9))
HALF_STREET = 6.0


def build(seed: int = 0) -> Scenario:
    rng = np.random.default_rng([seed, 500])
    b = WorldBuilder(500.0, 500.0, seed=seed)
    b.rect(0.5, 0.5, 499.5, 499.5)
    r = Roadmap()
    for x in STREETS:
        for y in STREETS:
            r.node(f"x{x:g}_{y:g}", x, y)
    for x in STREETS:
        r.edge(*[f"x{x:g}_{y:g}" for y in STREETS])
    for y in STREETS:
        r.edge(*[f"x{x:g}_{y:g}" for x in STREETS])
    b.keep_out = r.legs()
    for bx0, bx1 in zip(STREETS, STREETS[1:], strict=False):
        for by0, by1 in zip(STREETS, STREETS[1:], strict=False):
            lx0, lx1 = bx0 + HALF_STREET + 1.5, bx1 - HALF_STREET - 1.5   # kerb and pavement
            ly0, ly1 = by0 + HALF_STREET + 1.5, by1 - HALF_STREET - 1.5
            if rng.random() < 0.15:                                       # a park
                for _ in range(25):
                    b.post(rng.uniform(lx0 + 1, lx1 - 1), rng.uniform(ly0 + 1, ly1 - 1), 0.5)
                continue
            split_x = rng.random() < 0.7
            split_y = rng.random() < 0.7
            xs = [lx0, (lx0 + lx1) / 2, lx1] if split_x else [lx0, lx1]
            ys = [ly0, (ly0 + ly1) / 2, ly1] if split_y else [ly0, ly1]
            for a0, a1 in zip(xs, xs[1:], strict=False):
                for c0, c1 in zip(ys, ys[1:], strict=False):
                    s = rng.uniform(0.0, 4.0, 4)
                    x0, x1 = a0 + s[0], a1 - s[1]
                    y0, y1 = c0 + s[2], c1 - s[3]
                    if x1 - x0 < 5 or y1 - y0 < 5:
                        continue
                    b.rect(x0, y0, x1, y1, indoor=True)
                    # A recessed entrance on the street side: a notch in the facade.
                    if rng.random() < 0.5:
                        cx = rng.uniform(x0 + 2, x1 - 2)
                        b.segments.extend([(cx - 1.0, y0, cx - 1.0, y0 + 1.2),
                                           (cx + 1.0, y0, cx + 1.0, y0 + 1.2)])
    # Parked cars along some kerbs, clear of the lane centres.
    for _ in range(300):
        x, y = rng.choice(STREETS), rng.uniform(15, 485)
        if rng.random() < 0.5:
            b.box_if_clear(x + rng.choice([-4.5, 4.5]), y, 1.8, 4.4, 0.0, margin=2.0)
        else:
            b.box_if_clear(y, x + rng.choice([-4.5, 4.5]), 4.4, 1.8, 0.0, margin=2.0)
    for _ in range(6):
        b.magnetic(float(rng.uniform(20, 480)), float(rng.uniform(20, 480)), 8.0, 35.0)
    b.ramp(128.0, 246.0, 132.0, 254.0, 0.6, axis=1)
    b.rough_ground(300.0, 366.0, 320.0, 374.0, 0.08)
    world = b.build()

    def loop(ix0: int, iy0: int, ix1: int, iy1: int) -> list[str]:
        x0, y0, x1, y1 = STREETS[ix0], STREETS[iy0], STREETS[ix1], STREETS[iy1]
        return [f"x{x0:g}_{y0:g}", f"x{x1:g}_{y0:g}", f"x{x1:g}_{y1:g}", f"x{x0:g}_{y1:g}",
                f"x{x0:g}_{y0:g}"]

    robots = [
        RobotSpec("r1", loop(0, 0, 4, 4)),
        RobotSpec("r2", loop(4, 0, 8, 4)),
        RobotSpec("r3", loop(0, 4, 4, 8)),
        RobotSpec("r4", loop(4, 4, 8, 8)),
        RobotSpec("r5", loop(2, 2, 6, 6)),
        RobotSpec("r6", loop(1, 3, 7, 5)),
        RobotSpec("r7", loop(3, 1, 5, 7)),
        RobotSpec("r8", loop(0, 0, 8, 8)),
    ]
    for spec in robots:
        spec.speed_scale = 1.5
    movers = []
    for k in range(10):
        x = float(STREETS[int(rng.integers(0, len(STREETS)))])
        along = ((x + 2.0, 10.0), (x + 2.0, 490.0)) if k % 2 else ((10.0, x - 2.0),
                                                                   (490.0, x - 2.0))
        movers.append(Mover(f"car{k + 1}", along, speed=float(rng.uniform(2.0, 6.0)),
                            length=4.4, width=1.8, start_delay=float(rng.uniform(0, 30))))
    return Scenario(name="urban500", description=SUMMARY, world=world,
                    roadmap=r, robots=robots, movers=movers, datum=(281000.0, 6133000.0),
                    seed=seed)
