"""The named scenarios. ``load_scenario(name, seed)`` builds one (deterministic in the seed)."""

from __future__ import annotations

import importlib

from agent.sim.scenario import Scenario

SCENARIOS = ("small", "orsc", "phase2", "phase2long", "urban500")


def load_scenario(name: str, seed: int = 0) -> Scenario:
    """Build the named scenario's world, routes and movers; raises ValueError for an unknown
    name."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    module = importlib.import_module(f"agent.sim.scenarios.{name}")
    return module.build(seed=seed)
