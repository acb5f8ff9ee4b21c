"""``orsc``: a 70 m x 40 m agricultural shed with irregular temporary barriers, for five robots.

Like MAGIC 2010's ORSC venue: one big GPS-denied shed with wide doors, a grid of aisles, and
between them pens and temporary barriers at irregular angles (drawn from the seed, always clear
of the aisles). An apron road runs round the outside, where GPS works. The five robots enter by
different doors and each sweeps a band of aisles that overlaps its neighbours'.
"""

from __future__ import annotations

import numpy as np

from agent.sim.movers import Mover
from agent.sim.routes import Roadmap
from agent.sim.scenario import DOOR, RobotSpec, Scenario, WorldBuilder

SUMMARY = __doc__.splitlines()[0].split(": ", 1)[-1]
"""One line for listings (the docstring's first line without the name)."""

SHED = (7.0, 7.0, 77.0, 47.0)
AISLE_X = (14.0, 28.0, 42.0, 56.0, 70.0)
AISLE_Y = (14.0, 27.0, 40.0)


def build(seed: int = 0) -> Scenario:
    rng = np.random.default_rng([seed, 5])
    b = WorldBuilder(84.0, 54.0, seed=seed)
    b.rect(0.5, 0.5, 83.5, 53.5)
    x0, y0, x1, y1 = SHED
    b.rect(x0, y0, x1, y1, doors={"s": [(42.0, 4.0)], "w": [(27.0, 3.0)], "e": [(27.0, 3.0)],
                                  "n": [(20.0, DOOR)]}, indoor=True)
    # Structural columns along the long axis, between the aisle rows.
    for x in (21.0, 35.0, 49.0, 63.0):
        for y in (20.5, 33.5):
            b.post(float(x), y, 0.4)

    r = Roadmap()
    for x in AISLE_X:
        for y in AISLE_Y:
            r.node(f"g{x:g}_{y:g}", x, y)
        r.edge(*[f"g{x:g}_{y:g}" for y in AISLE_Y])
    for y in AISLE_Y:
        r.edge(*[f"g{x:g}_{y:g}" for x in AISLE_X])
    # Doors: a node either side of each.
    r.node("s_out", 42.0, 3.5)
    r.node("s_in", 42.0, 9.0)
    r.edge("s_out", "s_in", "g42_14")
    r.node("w_out", 3.5, 27.0)
    r.node("w_in", 9.0, 27.0)
    r.edge("w_out", "w_in", "g14_27")
    r.node("e_out", 80.5, 27.0)
    r.node("e_in", 75.0, 27.0)
    r.edge("e_out", "e_in", "g70_27")
    r.node("n_out", 20.0, 50.5)
    r.node("n_in", 20.0, 44.5)
    r.node("n_aisle", 20.0, 40.0)
    r.edge("n_out", "n_in", "n_aisle")
    r.edge("g14_40", "n_aisle", "g28_40")
    # Apron road around the shed.
    apron = [("ap_sw", 3.5, 3.5), ("ap_se", 80.5, 3.5), ("ap_ne", 80.5, 50.5),
             ("ap_nw", 3.5, 50.5)]
    for name, x, y in apron:
        r.node(name, x, y)
    starts = [r.node(f"start{k + 1}", x, 3.5) for k, x in enumerate((28, 34, 50, 56, 62))]
    r.edge("ap_sw", *starts[:2], "s_out", *starts[2:], "ap_se", "e_out", "ap_ne", "n_out",
           "ap_nw", "w_out", "ap_sw")
    b.keep_out = r.legs()

    # Temporary barriers and pens inside the shed's cells between aisles.
    for cx0, cx1 in zip(AISLE_X, AISLE_X[1:], strict=False):
        for cy0, cy1 in zip((y0, *AISLE_Y), (*AISLE_Y, y1), strict=False):
            for _ in range(12):
                x, y = rng.uniform(cx0 + 1, cx1 - 1), rng.uniform(cy0 + 1, cy1 - 1)
                if rng.random() < 0.25:
                    # A pen: three sides of a square, open on a random side.
                    size = rng.uniform(2.0, 3.5)
                    a = rng.uniform(0, np.pi)
                    corners = np.array([[0, 0], [size, 0], [size, size], [0, size]])
                    c, s = np.cos(a), np.sin(a)
                    pts = corners @ np.array([[c, s], [-s, c]]) + [x, y]
                    sides = np.array([[*pts[k], *pts[k + 1]] for k in range(3)])
                    if b.clear(sides, 1.0) and _inside(sides, SHED):
                        b.segments.extend(map(tuple, sides))
                else:
                    a = rng.uniform(-np.pi, np.pi)
                    length = rng.uniform(1.5, 5.0)
                    seg = np.array([[x, y, x + length * np.cos(a), y + length * np.sin(a)]])
                    if b.clear(seg, 1.0) and _inside(seg, SHED):
                        b.segments.append(tuple(seg[0]))
    # Outside: machinery along the apron, clear of the road.
    for _ in range(8):
        b.box_if_clear(rng.uniform(2, 82), rng.uniform(48.5, 52.5), 3.0, 1.6, 0.0, margin=1.2)
    b.box(60.0, 1.8, 1.6, 1.0)                          # an electric fence energiser
    b.magnetic(60.0, 1.8, 7.0, 30.0)
    b.magnetic(42.0, 27.0, 5.0, 20.0)                    # steel trusses mid-shed
    b.ramp(40.0, 3.0, 44.0, 7.0, 0.3, axis=1)            # the ramp up to the big door
    b.rough_ground(24.0, 12.5, 46.0, 15.5, 0.05)
    world = b.build()

    robots = [
        RobotSpec("r1", ["start1", "w_out", "g14_27", "g14_14", "g28_14", "g28_40", "g14_40",
                         "n_aisle", "n_out"]),
        RobotSpec("r2", ["start2", "s_out", "g42_14", "g28_14", "g28_27", "g42_27", "g42_40",
                         "g28_40", "g28_14"]),
        RobotSpec("r3", ["start3", "s_out", "g42_14", "g56_14", "g56_40", "g42_40", "g42_27",
                         "g14_27"]),
        RobotSpec("r4", ["start4", "e_out", "g70_27", "g70_14", "g56_14", "g56_27", "g70_27",
                         "g70_40", "g56_40", "g42_40"]),
        RobotSpec("r5", ["start5", "ap_ne", "n_out", "n_aisle", "g28_40", "g28_27", "g56_27",
                         "g56_14", "s_out"]),
    ]
    for k, spec in enumerate(robots):
        spec.start_delay = 3.0 * k
        spec.start_heading = np.pi / 2
    # Movers walk beside the robots' lanes, not on them (robots and movers do not plan around
    # each other; crossings are brief).
    movers = [
        Mover("farmer", ((14.0, 27.7), (70.0, 27.7)), speed=0.7, start_delay=15.0),
        Mover("calf", ((28.0, 40.7), (56.0, 40.7)), speed=0.4, length=1.2, width=0.5),
        Mover("quad_bike", ((1.9, 5.0), (1.9, 49.0)), speed=2.0, length=1.8, width=1.0),
    ]
    return Scenario(name="orsc", description=SUMMARY, world=world, roadmap=r,
                    robots=robots, movers=movers, datum=(279900.0, 6130700.0), seed=seed)


def _inside(segments: np.ndarray, rect: tuple[float, float, float, float],
            margin: float = 0.8) -> bool:
    x0, y0, x1, y1 = rect
    xs, ys = segments[:, [0, 2]], segments[:, [1, 3]]
    return bool((xs > x0 + margin).all() and (xs < x1 - margin).all()
                and (ys > y0 + margin).all() and (ys < y1 - margin).all())
