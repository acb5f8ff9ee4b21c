"""``phase2long``: the ``phase2`` showground and fleet on a mission of over 20 minutes.

Each robot drives its ``phase2`` route out and then back the same way to its start line (the
return leg revisits every stable block and yard it mapped, as a robot sent home does), so the
mission lasts about twice the ``phase2`` routes: the long mission of issue 19
(``magicmap bench longrun``).
"""

from __future__ import annotations

from dataclasses import replace

from agent.sim.scenario import Scenario
from agent.sim.scenarios import phase2

SUMMARY = __doc__.splitlines()[0].split(": ", 1)[-1]
"""One line for listings (the docstring's first line without the name)."""


def build(seed: int = 0) -> Scenario:
    base = phase2.build(seed=seed)
    robots = [replace(spec, visits=[*spec.visits, *reversed(spec.visits[:-1])])
              for spec in base.robots]
    return Scenario(name="phase2long", description=SUMMARY, world=base.world,
                    roadmap=base.roadmap, robots=robots, movers=base.movers, datum=base.datum,
                    seed=seed)
