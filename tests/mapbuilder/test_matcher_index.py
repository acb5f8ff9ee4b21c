"""The matcher's per-cycle views of the graph, built from its arrays, equal the per-edge ones."""

from __future__ import annotations

import numpy as np

from agent.mapbuilder.matcher.candidates import footprint, local_known_box
from agent.mapbuilder.matcher.cycle import MatchingCycle, joined_pairs
from agent.mapbuilder.matcher.prior import GraphIndex, _adjacency, index_graph
from agent.mapbuilder.optimizer import PoseGraph
from tests.support.synthetic_maps import make_submaps, make_world


def _graph() -> PoseGraph:
    rng = np.random.default_rng(5)
    g = PoseGraph()
    for k in range(30):
        g.add_node(("r", k), rng.normal(0, 5, 3))
    for k in range(29):
        info = np.diag(rng.uniform(10, 100, 3))
        g.add_edge(("r", k), ("r", k + 1), rng.normal(0, 1, 3), info)
    g.add_edge(("r", 3), ("r", 20), rng.normal(0, 1, 3), np.eye(3))
    g.add_prior(("r", 0), np.zeros(3), np.eye(3))
    return g


def _same(a: GraphIndex, b: GraphIndex) -> bool:
    if a.anchored != b.anchored or list(a.adjacency) != list(b.adjacency):
        return False
    return all(len(a.adjacency[k]) == len(b.adjacency[k]) and all(
        o1 == o2 and np.array_equal(z1, z2) and np.array_equal(c1, c2)
        for (o1, z1, c1), (o2, z2, c2) in zip(a.adjacency[k], b.adjacency[k], strict=True))
        for k in a.adjacency)


def test_index_equals_the_per_edge_index():
    g = _graph()
    edges = g.edges()
    old = GraphIndex(_adjacency(g, edges), {e.key_i for e in edges if e.key_j is None})
    assert _same(index_graph(g), old)
    assert joined_pairs(g) == {frozenset((e.key_i, e.key_j)) for e in g.edges()
                               if e.key_j is not None}


def test_footprints_equal_the_per_submap_ones():
    world = make_world(80.0, 80.0, seed=2)
    submaps, poses = make_submaps(world, 12, robots=2, seed=2)
    g = PoseGraph()
    for sid, p in list(poses.items())[:10]:  # two submaps not placed: left out
        g.add_node(sid, p)
    fps = MatchingCycle().footprints(g, submaps)
    assert fps == {sid: footprint(local_known_box(sm), g.pose(sid))
                   for sid, sm in submaps.items() if sid in g}


def test_index_grown_from_the_last_one_equals_a_fresh_index():
    """An index updated from the previous pass's (new nodes, new constraints, new priors)
    equals one built afresh; a graph that is not a growth of the indexed one (a constraint
    removed, or different measurements under the same ids) is indexed afresh."""
    g = _graph()
    prev = index_graph(g)
    g.add_node(("r", 30), (1.0, 2.0, 0.3))
    g.add_edge(("r", 20), ("r", 30), (0.5, 0.1, 0.2), np.diag([50.0, 60.0, 70.0]))
    g.add_edge(("r", 2), ("r", 30), (0.1, 0.1, 0.0), np.eye(3))
    g.add_prior(("r", 30), np.zeros(3), np.eye(3))
    snap = g.copy()  # the matcher indexes a fresh copy each pass
    grown = index_graph(snap, prev)
    assert grown._edge_ids is not None and _same(grown, index_graph(snap))
    assert grown.flat() == index_graph(snap).flat()
    other = _graph()
    other.remove_edge(other.edge_ids()[0])
    assert _same(index_graph(other, index_graph(snap)), index_graph(other))
    changed = _graph()
    changed._edges.z[0] += 1.0  # same ids and nodes, another measurement
    assert _same(index_graph(changed, index_graph(_graph())), index_graph(changed))
