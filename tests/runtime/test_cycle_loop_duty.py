"""The cycle loop holds the matcher off to keep its duty share, but not after the first pass
that searched: that pass also opened the GPU device and built its pipelines, seconds once on
lavapipe, and held off four times that, a robot's matcher sat out most of a short mission."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import pytest

from agent.runtime.cycle import CycleOptions, CycleResult, MapbuilderCycle
from agent.runtime.cycle_loop import CycleLoop
from tests.runtime.test_cycle_lockdowns import _robot_graph


@pytest.mark.slow  # two real matching passes on the CPU rasteriser: seconds
def test_the_first_searching_pass_is_not_held_off_and_the_next_is() -> None:
    graph, _, _ = _robot_graph()
    emitted: list = []
    agent = SimpleNamespace(cycle=MapbuilderCycle(graph, "r1", CycleOptions(matcher_duty=0.2)),
                            clock=SimpleNamespace(now=lambda: 0.0), fleet="f1", id="r1",
                            _emit=lambda message, stamp: emitted.append(message))
    loop = CycleLoop(agent)
    first = CycleResult()
    asyncio.run(loop._match_in_thread(first))
    assert first.matches_tried > 0
    assert loop._matcher_free_at == 0.0  # free at once: the set-up is not the matcher's share
    second = CycleResult()
    asyncio.run(loop._match_in_thread(second))
    assert second.matches_tried > 0  # nothing was applied to the graph: the pair again
    # held off for (1 - duty) / duty = 4 times the pass
    assert loop._matcher_free_at > time.perf_counter()
