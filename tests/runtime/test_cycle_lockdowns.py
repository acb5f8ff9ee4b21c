"""A robot's loop closures are not pinned to the master's lockdowns.

A robot holds every locked submap fixed in its optimiser. Its matcher must still judge a loop
closure by what the constraints know: fixed, two locked submaps have a relative covariance of
zero, the matcher's prior shrinks to its floor (a few cm) around the locked estimate and the
match confirms that estimate however wrong it is (the long mission's bent map, docs/agent.md,
"Lockdowns and loop closures").
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import compose, relative
from agent.mapbuilder.matcher.prior import relative_pose_prior
from agent.runtime.cycle import CycleOptions, MapbuilderCycle
from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from protocol.submap import SubmapId
from tests.support.synthetic_scans import build_submap, free_start, make_world, straight_path

ODO_SIGMA = (0.3, 0.3, 0.01)  # honest for a chain that drifts 1 m over five submaps
GPS_SIGMA = (2.0, 2.0, 0.17)
DRIFT = np.array([0.2, 0.0, 0.0])  # per odometry edge: the chain's unmodelled drift


def _info(sigma: tuple[float, float, float]) -> np.ndarray:
    return np.diag(1.0 / np.square(sigma))


def _robot_graph(seed: int = 3):
    """Robot r1 drives away from submap 0 and comes back over it (submap 5): its odometry
    drifts 1 m, the master has optimised and locked every submap at the drifted poses."""
    world = make_world(seed=seed)
    start = free_start(world, np.random.default_rng(seed))
    out = straight_path(start, 4.0)
    truth = [start]
    for _ in range(4):
        truth.append(compose(truth[-1], np.array([4.0, 0.0, 0.0])))
    back = compose(start, np.array([0.3, 0.2, 0.05]))  # the return pass, near the start
    truth.append(back)
    g = FleetGraph(honour_lockdowns=True, own_robot="r1", gps_correlation_s=0.0)
    ids = [SubmapId("r1", k) for k in range(6)]
    for k in (0, 5):
        path = out if k == 0 else straight_path(back, 4.0)
        g.add_submap(build_submap(world, path, ids[k], seed=k))
    est = [truth[0]]
    for k in range(5):
        z = relative(truth[k], truth[k + 1]) + DRIFT
        g.add_relative(Relative(f"odometry:r1:{k}", "odometry", ids[k], ids[k + 1], z,
                                _info(ODO_SIGMA)))
        est.append(compose(est[-1], z))
    g.add_prior(Prior("gps:r1:0", "gps", ids[0], truth[0], _info(GPS_SIGMA)))
    for k, sid in enumerate(ids):
        g.apply_lockdown(sid, est[k], 0)  # the master's poses: the drifted chain
    return g, ids, truth


@pytest.mark.slow  # a real matching pass on the CPU: seconds
def test_a_robot_matches_locked_submaps_against_what_the_constraints_know():
    g, ids, truth = _robot_graph()
    cycle = MapbuilderCycle(g, "r1", CycleOptions(match_budget_s=30.0))
    assert all(g.graph.is_fixed(k) for k in ids)  # the robot's optimiser holds them
    snap_graph, _ = snap = cycle.snapshot()
    assert all(g.graph.is_fixed(k) for k in ids)  # the snapshot is a copy
    prior = relative_pose_prior(snap_graph, ids[0], ids[5])
    # five 0.3 m odometry edges: the honest relative sigma is over half a metre, not the
    # matcher's few-cm floor that two fixed nodes would give
    assert np.sqrt(prior.covariance[0, 0]) > 0.4
    tried, found = cycle.match(snap, now=1.0)
    true_z = relative(truth[0], truth[5])
    hits = [f for f in found if (f[0], f[1]) == (ids[0], ids[5])]
    assert hits, f"no loop closure 0->5 among {tried} tries"
    z = hits[0][2]
    assert np.hypot(*(z[:2] - true_z[:2])) < 0.15  # the truth, not the locked estimate 1 m off
