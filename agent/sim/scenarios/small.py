"""``small``: a 40 m x 30 m site for the default three-robot demo (about 2-3 minutes).

A building on the west (four rooms off a 2 m corridor, 90 cm doorways, GPS-denied) and a yard on
the east (parked cars, a container, bollards, a loading ramp, a rough patch, a transformer that
deflects the compass). The three routes all pass the entrance and the corridor, so the robots'
submaps overlap and the matcher can join them.
"""

from __future__ import annotations

import numpy as np

from agent.sim.movers import Mover
from agent.sim.routes import Roadmap
from agent.sim.scenario import DOOR, RobotSpec, Scenario, WorldBuilder

SUMMARY = __doc__.splitlines()[0].split(": ", 1)[-1]
"""One line for listings (the docstring's first line without the name)."""


def build(seed: int = 0) -> Scenario:
    b = WorldBuilder(40.0, 30.0, seed=seed)
    b.rect(0.3, 0.3, 39.7, 29.7)                         # perimeter fence
    # Building x 2..22, y 4..27: main entrance (1.2 m) south into the corridor, a side door east.
    b.rect(2.0, 4.0, 22.0, 27.0, doors={"s": [(11.5, 1.2)], "e": [(21.0, DOOR)]}, indoor=True)
    b.wall(10.5, 4.0, 10.5, 27.0, gaps=[(9.5 - 4.0, DOOR), (21.0 - 4.0, DOOR)])
    b.wall(12.5, 4.0, 12.5, 27.0, gaps=[(9.5 - 4.0, DOOR), (21.0 - 4.0, DOOR)])
    b.wall(2.0, 15.0, 10.5, 15.0)
    b.wall(12.5, 15.0, 22.0, 15.0, gaps=[(17.0 - 12.5, DOOR)])
    # Furniture: tables, shelves along walls, columns.
    b.box(7.0, 5.6, 1.6, 0.8)
    b.box(3.0, 11.0, 0.6, 3.0)
    b.box(20.5, 7.0, 0.8, 2.0)
    b.box(15.0, 12.5, 1.8, 0.9, angle=0.3)
    b.box(19.0, 25.5, 2.0, 0.6)
    for x in (5.0, 8.0):
        b.post(x, 18.0)
    b.box(14.5, 18.0, 1.2, 1.2)
    # Yard furniture.
    b.box(30.0, 13.0, 4.4, 1.8)
    b.box(30.5, 19.5, 4.4, 1.8, angle=0.1)
    b.box(36.5, 25.5, 6.0, 2.4)
    for y in (8.0, 11.0, 14.0, 17.0):
        b.post(26.0, y, 0.25)
    b.box(30.0, 25.2, 1.4, 1.0)                           # transformer
    b.wall(32.5, 6.5, 39.7, 6.5, gaps=[(3.5, 2.0)])       # a fence with a gate
    b.magnetic(30.0, 25.2, 6.0, 35.0)
    b.ramp(25.0, 21.5, 29.0, 23.5, 0.4)
    b.rough_ground(34.5, 8.0, 38.0, 17.0, 0.08)
    world = b.build()

    r = Roadmap()
    for name, x, y in [
        ("start1", 33.0, 2.2), ("start2", 35.0, 2.2), ("start3", 37.0, 2.2),
        ("south", 24.0, 2.2), ("gate", 36.0, 5.0), ("yard_se", 36.0, 8.0),
        ("yard_e", 36.0, 21.5), ("yard_ne", 33.0, 22.5), ("yard_n", 24.0, 22.5),
        ("yard_c", 24.0, 10.0), ("yard_c2", 24.0, 16.3), ("yard_cars", 33.0, 16.3),
        ("entry_out", 11.5, 2.2), ("entry_in", 11.5, 5.2), ("park", 7.0, 2.2),
        ("c9", 11.5, 9.5), ("c21", 11.5, 21.0), ("c_n", 11.5, 25.5),
        ("w1_door", 9.3, 9.5), ("w1", 6.0, 9.5), ("w1_a", 4.5, 6.5), ("w1_b", 5.5, 13.5),
        ("e1_door", 13.7, 9.5), ("e1", 17.0, 9.5), ("e1_a", 18.5, 5.8), ("e1_top", 17.0, 13.8),
        ("e2_bot", 17.0, 16.2), ("e2", 17.0, 21.0), ("e2_door", 13.7, 21.0),
        ("e2_side", 20.8, 21.0), ("side_out", 23.3, 21.0),
        ("w2_door", 9.3, 21.0), ("w2", 6.0, 21.0), ("w2_a", 4.0, 25.0), ("w2_b", 6.5, 16.5),
    ]:
        r.node(name, x, y)
    r.edge("start1", "start2", "start3")
    r.edge("south", "start1")
    r.edge("start2", "gate", "yard_se", "yard_e", "yard_ne", "yard_n", "side_out")
    r.edge("yard_n", "yard_c", "south")
    r.edge("yard_c", "yard_c2", "yard_cars", "yard_e")
    r.edge("south", "entry_out", "entry_in", "c9", "c21", "c_n")
    r.edge("entry_out", "park")
    r.edge("c9", "w1_door", "w1", "w1_a")
    r.edge("w1", "w1_b")
    r.edge("c9", "e1_door", "e1", "e1_a")
    r.edge("e1", "e1_top", "e2_bot", "e2", "e2_side", "side_out")
    r.edge("e2", "e2_door", "c21")
    r.edge("c21", "w2_door", "w2", "w2_a")
    r.edge("w2", "w2_b")

    robots = [
        RobotSpec("r1", ["start1", "entry_in", "w1", "w1_a", "w1_b", "w1", "c9", "c21", "w2",
                         "w2_a", "w2_b", "w2", "c21", "c_n"], start_heading=np.pi),
        RobotSpec("r2", ["start2", "yard_se", "yard_e", "yard_n", "side_out", "e2", "e1",
                         "e1_a", "e1", "c9", "entry_in", "park"],
                  start_delay=4.0, start_heading=np.pi / 2),
        RobotSpec("r3", ["start3", "start1", "yard_c", "yard_cars", "yard_e", "yard_n",
                         "south", "entry_in", "c21", "e2", "e2_side", "side_out"],
                  start_delay=16.0, start_heading=np.pi),
    ]
    # The start delays are chosen so that the three robots never come within 1.8 m of each
    # other (they do not plan around each other; the schedule keeps them apart).
    movers = [
        Mover("person_yard", ((26.9, 5.0), (26.9, 15.0)), speed=0.6),
        Mover("person_w2", ((2.9, 16.5), (2.9, 26.0)), speed=0.4, start_delay=10.0),
    ]
    return Scenario(name="small", description=SUMMARY, world=world,
                    roadmap=r, robots=robots, movers=movers, datum=(281200.0, 6132400.0),
                    seed=seed)
