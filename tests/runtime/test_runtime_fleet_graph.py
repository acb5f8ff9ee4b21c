"""The fleet graph places out-of-order messages, honours lockdowns, and the master's policy
locks exactly the submaps that moved."""

from __future__ import annotations

import numpy as np

from agent.geometry import compose
from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions
from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from gcs_master.lockdown import LockdownOptions, LockdownPolicy
from protocol.submap import SubmapId

ODO = np.diag([100.0, 100.0, 400.0])
GPS = np.diag([0.04, 0.04, 0.0])


def chain(robot: str, n: int, step=(4.0, 0.0, 0.0)) -> list[Relative]:
    return [Relative(f"odometry:{robot}:{k}:{robot}:{k + 1}", "odometry", SubmapId(robot, k),
                     SubmapId(robot, k + 1), np.array(step), ODO) for k in range(n - 1)]


def test_edges_before_nodes_are_placed_once_an_end_is_known() -> None:
    g = FleetGraph()
    edges = chain("r1", 4)
    for e in reversed(edges):  # newest first: nothing can be placed yet
        g.add_relative(e)
    assert len(g.graph) == 0 and len(g.pending_edges()) == 3
    g.add_prior(Prior("gps:r1:0", "gps", SubmapId("r1", 0), np.array([10.0, 5.0, 0.0]),
                      np.diag([1.0, 1.0, 1.0])))
    assert g.pending_edges() == [] and len(g.graph) == 4
    np.testing.assert_allclose(g.graph.pose(SubmapId("r1", 3)), [22.0, 5.0, 0.0])
    assert not g.add_relative(edges[0])  # a duplicate is a no-op


def test_lockdowns_fix_nodes_on_non_master_only() -> None:
    sid = SubmapId("r1", 1)
    for master in (False, True):
        g = FleetGraph(honour_lockdowns=not master)
        for e in chain("r1", 3):
            g.add_relative(e)
        g.add_prior(Prior("gps:r1:0", "gps", SubmapId("r1", 0), np.zeros(3), np.eye(3)))
        assert g.apply_lockdown(sid, np.array([4.5, 0.2, 0.01]), 0)
        assert not g.apply_lockdown(sid, np.array([9.0, 9.0, 0.0]), 0)  # stale epoch
        SpaOptimizer(SpaOptions()).optimize(g.graph)
        if master:
            assert not g.graph.is_fixed(sid)
        else:
            assert g.graph.is_fixed(sid)
            np.testing.assert_allclose(g.graph.pose(sid), [4.5, 0.2, 0.01])


def test_lockdown_before_any_constraint_places_the_node() -> None:
    g = FleetGraph()
    sid = SubmapId("r2", 7)
    g.apply_lockdown(sid, np.array([1.0, 2.0, 0.3]), 3)
    assert sid in g.graph and g.graph.is_fixed(sid)
    g.add_relative(Relative("odometry:r2:7:r2:8", "odometry", sid, SubmapId("r2", 8),
                            np.array([1.0, 0.0, 0.0]), ODO))
    np.testing.assert_allclose(g.graph.pose(SubmapId("r2", 8)),
                               compose(np.array([1.0, 2.0, 0.3]), np.array([1.0, 0.0, 0.0])))


def test_gauge_priors_do_not_bias_the_solution() -> None:
    """Two agents that placed the same chain from different first guesses agree after
    optimisation to well under a millimetre (the gauge priors are 10 km wide)."""
    sols = []
    for first in (np.zeros(3), np.array([30.0, -20.0, 1.0])):
        g = FleetGraph()
        # a near-zero prior only to make the first placement (and its gauge prior) differ
        g.add_prior(Prior("p0", "gps", SubmapId("r1", 0), first, 1e-9 * np.eye(3)))
        for e in chain("r1", 5):
            g.add_relative(e)
        for k in range(5):
            g.add_prior(Prior(f"gps:r1:{k}", "gps", SubmapId("r1", k),
                              np.array([4.0 * k + 0.3 * (-1) ** k, 1.0, 0.0]),
                              GPS + 1e-3 * np.eye(3)))
        SpaOptimizer(SpaOptions()).optimize(g.graph)
        sols.append(np.array([g.graph.pose(SubmapId("r1", k)) for k in range(5)]))
    assert np.max(np.abs(sols[0] - sols[1])) < 1e-3


def test_lockdown_policy_locks_new_and_moved_submaps_only() -> None:
    pol = LockdownPolicy(LockdownOptions(translation_m=0.05, rotation_rad=np.deg2rad(0.5)))
    a, b, c = SubmapId("r1", 0), SubmapId("r1", 1), SubmapId("r2", 0)
    poses = {a: np.zeros(3), b: np.array([4.0, 0.0, 0.0])}
    first = pol.select(poses)
    assert {k for k, _, rev in first} == {a, b} and all(rev == 0 for _, _, rev in first)
    assert pol.select(poses) == []
    poses = {a: np.array([0.04, 0.0, 0.0]), b: np.array([4.0, 0.0, np.deg2rad(0.6)]),
             c: np.array([1.0, 1.0, 0.0])}
    second = {k: rev for k, _, rev in pol.select(poses)}
    assert second == {b: 1, c: 0}  # a moved only 4 cm
    poses[a] = np.array([0.06, 0.0, 0.0])  # 6 cm from its lock at the origin
    assert [k for k, _, _ in pol.select(poses)] == [a]


def test_lockdown_select_array_agrees_with_select_as_the_graph_grows() -> None:
    """The array path (aligned with the graph's appended keys) chooses what the mapping path
    chooses, with the same revisions, across growth, a restore and a reordered call."""
    rng = np.random.default_rng(3)
    by_map, by_array = LockdownPolicy(), LockdownPolicy()
    keys: list = []
    poses = np.zeros((0, 3))
    for step in range(12):
        new = [SubmapId(f"r{step % 3}", step * 10 + k) for k in range(int(rng.integers(0, 4)))]
        keys += new
        poses = np.vstack([poses, rng.normal(0, 5, (len(new), 3))])
        poses += rng.normal(0, 0.04, poses.shape) * (rng.random((len(poses), 1)) < 0.5)
        if step == 6:  # a lockdown found in the store after a restart
            for pol in (by_map, by_array):
                pol.restore(keys[0], poses[0] + 1.0, 7)
        order = keys[::-1] if step == 9 else keys  # not an extension: realigned from scratch
        arr = np.array([poses[keys.index(k)] for k in order]).reshape(-1, 3)
        a = by_map.select(dict(zip(order, arr, strict=True)))
        b = by_array.select_array(list(order), arr)
        assert [(k, rev) for k, _, rev in a] == [(k, rev) for k, _, rev in b]
        assert all(np.array_equal(p, q) for (_, p, _), (_, q, _) in zip(a, b, strict=True))
    assert by_map.revisions == by_array.revisions
    assert by_array.revisions[keys[0]] >= 8  # the restored revision was carried on


def test_own_first_submap_without_any_fix_is_placed_at_the_origin() -> None:
    from protocol.submap import Submap

    def grid(robot: str, seq: int) -> Submap:
        z = np.full((4, 4), 128, dtype=np.uint8)
        return Submap(SubmapId(robot, seq), 0.1, (0.0, 0.0), z, np.zeros_like(z), 1.0)

    other = FleetGraph()  # another agent does not guess where r1 is
    other.add_submap(grid("r1", 0))
    assert len(other.graph) == 0
    g = FleetGraph(own_robot="r1")
    g.add_submap(grid("r1", 3))
    assert SubmapId("r1", 3) not in g.graph  # mid-chain: wait for its edges
    for e in chain("r1", 3):
        g.add_relative(e)
    assert len(g.graph) == 0
    g.add_submap(grid("r1", 0))
    np.testing.assert_allclose(g.graph.pose(SubmapId("r1", 2)), [8.0, 0.0, 0.0])


def test_consecutive_gps_priors_share_their_information() -> None:
    """GPS error is correlated over ~30 s: priors 5 s apart each count 5 / 60 of a fix, the
    first in full, whatever order they arrive in; a late-arriving earlier prior re-weights the
    one after it, so every agent holding the same priors weighs them alike."""
    info = np.diag([0.25, 0.25, 30.0])
    priors = [Prior(f"gps:r1:{k}", "gps", SubmapId("r1", k), np.array([4.0 * k, 0.0, 0.0]), info,
                    stamp=5.0 * k) for k in range(4)]
    in_order, shuffled = FleetGraph(), FleetGraph()
    for e in chain("r1", 4):
        in_order.add_relative(e)
        shuffled.add_relative(e)
    for p in priors:
        in_order.add_prior(p)
    for k in (2, 0, 3, 1):
        shuffled.add_prior(priors[k])
    for g in (in_order, shuffled):
        assert [g.gps_weight(p.id) for p in priors] == [1.0, 5 / 60, 5 / 60, 5 / 60]
        unary = {e.edge_id: e.information for e in g.graph.edges() if e.key_j is None}
        np.testing.assert_allclose(unary["gps:r1:2"], info * 5 / 60)
        np.testing.assert_allclose(unary["gps:r1:0"], info)
    # a prior far from the previous one (beyond twice the correlation time) counts in full
    g = FleetGraph()
    g.add_prior(priors[0])
    g.add_prior(Prior("gps:r1:9", "gps", SubmapId("r1", 9), np.zeros(3), info, stamp=100.0))
    assert g.gps_weight("gps:r1:9") == 1.0
