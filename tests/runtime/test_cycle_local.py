"""On a large graph the cycle re-solves only around what changed, with a full solve every
``full_every`` optimising cycles; a small graph is solved whole (the behaviour demos see)."""

from __future__ import annotations

import numpy as np

from agent.runtime.cycle import CycleOptions, MapbuilderCycle
from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from protocol.submap import SubmapId

INFO = np.diag([100.0, 100.0, 1000.0])


def _odo(k: int) -> Relative:
    return Relative(f"odometry:r1:{k}", "odometry", SubmapId("r1", k), SubmapId("r1", k + 1),
                    np.array([4.0, 0.0, 0.0]), INFO)


def _gps(k: int, x: float) -> Prior:
    return Prior(f"gps:r1:{k}", "gps", SubmapId("r1", k), np.array([x, 0.0, 0.0]),
                 np.diag([1.0, 1.0, 10.0]))


def _chain(n: int) -> FleetGraph:
    g = FleetGraph(gps_correlation_s=0.0)
    g.add_prior(_gps(0, 0.0))
    for k in range(n - 1):
        g.add_relative(_odo(k))
    return g


def test_local_updates_move_only_the_neighbourhood_until_the_full_solve():
    g = _chain(40)
    cyc = MapbuilderCycle(g, "gcs", CycleOptions(matcher=False, local_above=10, local_depth=3,
                                                 full_every=3), lockdown_policy=None)
    first = cyc.step(1.0)
    assert first.optimized and not first.local  # nothing touched yet was known: full
    before = g.graph.pose_array().copy()
    g.add_prior(_gps(39, 4.0 * 39 + 2.0))  # pulls the far end of the chain by 2 m
    res = cyc.step(2.0)
    assert res.local
    moved = np.abs(g.graph.pose_array() - before).max(axis=1) > 1e-6
    assert moved[39] and not moved[:30].any()  # only the end's neighbourhood moved
    g.add_prior(_gps(38, 4.0 * 38 + 2.0))
    assert cyc.step(3.0).local
    g.add_prior(_gps(37, 4.0 * 37 + 2.0))
    res = cyc.step(4.0)
    assert not res.local  # the third optimising cycle solves the whole graph
    assert np.abs(g.graph.pose_array() - before).max(axis=1)[:30].max() > 1e-6


def test_small_graphs_and_switches_are_solved_whole():
    g = _chain(8)
    cyc = MapbuilderCycle(g, "gcs", CycleOptions(matcher=False), lockdown_policy=None)
    cyc.step(1.0)
    g.add_prior(_gps(7, 30.0))
    assert not cyc.step(2.0).local  # 8 nodes: under local_above
    big = _chain(40)
    cyc = MapbuilderCycle(big, "gcs", CycleOptions(matcher=False, local_above=10),
                          lockdown_policy=None)
    cyc.step(1.0)
    big.switch("odometry:r1:20", False, 1)
    assert not cyc.step(2.0).local  # an operator switch needs the whole graph
