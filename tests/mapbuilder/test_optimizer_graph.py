"""PoseGraph bookkeeping and bad input: clear GraphError naming the constraint, nothing changed."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.optimizer import GraphError, PoseGraph
from protocol.submap import SubmapId


def _graph() -> PoseGraph:
    g = PoseGraph()
    g.add_node(SubmapId("r1", 0), (0.0, 0.0, 0.0))
    g.add_node(SubmapId("r1", 1), (1.0, 0.0, 0.1))
    g.add_node(SubmapId("r2", 0), (0.0, 5.0, 3.0))
    g.add_edge(SubmapId("r1", 0), SubmapId("r1", 1), (1.0, 0.0, 0.1), np.eye(3), edge_id="odo")
    g.add_prior(SubmapId("r2", 0), (0.0, 5.0, 3.0), np.eye(3), edge_id="gps")
    return g


def _snapshot(g: PoseGraph):
    return (g.keys(), g.pose_array().tolist(), [(e.edge_id, e.key_i, e.key_j, e.z.tolist(),
                                                 e.information.tolist()) for e in g.edges()],
            [g.is_fixed(k) for k in g.keys()], g.structure_version)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r9", 0), (0, 0, 0), np.eye(3),
                              edge_id="m7"), "m7.*unknown node"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, np.nan, 0), np.eye(3),
                              edge_id="m7"), "m7.*measurement has NaN"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0),
                              np.diag([1.0, 1.0, np.nan]), edge_id="m7"), "m7.*NaN"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0),
                              np.diag([1.0, -1.0, 1.0]), edge_id="m7"),
         "m7.*not positive definite"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0),
                              np.diag([1.0, 0.0, 1.0]), edge_id="m7"),
         "m7.*not positive definite"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0),
                              np.array([[1.0, 0.5, 0], [0, 1.0, 0], [0, 0, 1.0]]),
                              edge_id="m7"), "m7.*not symmetric"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0), np.eye(3),
                              edge_id="odo"), "duplicate edge id 'odo'"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r1", 0), (0, 0, 0), np.eye(3)),
         "two different nodes"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0), np.eye(3)),
         "measurement must be"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0), np.eye(2)),
         "3x3"),
        (lambda g: g.add_prior(SubmapId("r3", 0), (0, 0, 0), np.eye(3), edge_id="g2"),
         "g2.*unknown node"),
        (lambda g: g.add_prior(SubmapId("r1", 0), (0, 0, 0), -np.eye(3), edge_id="g2"),
         "g2.*not positive definite"),
        (lambda g: g.add_node(SubmapId("r1", 0), (0, 0, 0)), "duplicate node"),
        (lambda g: g.add_node(SubmapId("r1", 5), (0, np.inf, 0)), "NaN or infinite"),
        (lambda g: g.add_node(["r1", 5], (0, 0, 0)), "must be hashable"),
        (lambda g: g.remove_edge("nope"), "unknown edge id"),
        (lambda g: g.set_fixed(SubmapId("r5", 1)), "unknown node"),
        (lambda g: g.add_edge(SubmapId("r1", 0), SubmapId("r2", 0), (0, 0, 0), np.eye(3),
                              robust="tukey"), "unknown robust kernel"),
    ],
)
def test_bad_input_raises_graph_error_and_changes_nothing(call, message):
    g = _graph()
    before = _snapshot(g)
    with pytest.raises(GraphError, match=message):
        call(g)
    assert _snapshot(g) == before


def test_bulk_add_is_all_or_nothing():
    g = _graph()
    before = _snapshot(g)
    with pytest.raises(GraphError, match="line 2"):
        g.add_edges([SubmapId("r1", 0), SubmapId("r1", 1)], [SubmapId("r2", 0), SubmapId("r2", 0)],
                    np.zeros((2, 3)), np.stack([np.eye(3), -np.eye(3)]),
                    labels=["line 1", "line 2"])
    assert _snapshot(g) == before


def test_graph_error_is_a_value_error():
    assert issubclass(GraphError, ValueError)


def test_edges_remove_fix_and_views():
    g = _graph()
    a, b, c = SubmapId("r1", 0), SubmapId("r1", 1), SubmapId("r2", 0)
    m = g.add_edge(b, c, (0.0, 5.0, 2.9), np.eye(3), kind="match", robust="cauchy")
    assert set(g.edges_of(b)) == {"odo", m}
    assert set(g.edges_of(c)) == {"gps", m}
    assert g.edge(m).kind == "match" and g.edge(m).robust.name == "cauchy"
    assert g.edge("gps").is_prior and g.num_priors == 1 and g.num_edges == 2
    g.remove_edge("odo")
    assert g.num_edges == 1 and g.edge(m).key_i == b  # the moved row keeps its identity
    assert g.edges_of(a) == []
    g.set_fixed(a, pose=(3.0, 4.0, 7.0))
    assert g.is_fixed(a) and g.pose(a)[2] == pytest.approx(7.0 - 2 * np.pi)
    g.unfix(a)
    assert not g.is_fixed(a)
    assert len(g) == 3 and a in g and SubmapId("r7", 0) not in g
    assert set(g.poses()) == {a, b, c}
    assert set(g.edge_errors()) == {m, "gps"}


def test_copy_is_independent():
    g = _graph()
    h = g.copy()
    h.set_pose(SubmapId("r1", 0), (9.0, 9.0, 0.0))
    h.add_edge(SubmapId("r1", 1), SubmapId("r2", 0), (0, 0, 0), np.eye(3))
    assert g.pose(SubmapId("r1", 0))[0] == 0.0 and g.num_edges == 1 and h.num_edges == 2
    assert h.cost() != g.cost()


def test_copy_holds_the_same_graph_and_edits_like_it():
    """The copy (rows copied as they are, not re-added) has every array, id, kind, kernel and
    fixed flag of the original, and a removal or a growth acts on it as on the original."""
    g = _graph()
    g.add_edge(SubmapId("r1", 1), SubmapId("r2", 0), (1, 0, 0.1), np.eye(3), robust="cauchy",
               edge_id="rb")
    g.set_fixed(SubmapId("r2", 0))
    h = g.copy()
    for k, v in g.arrays().items():
        assert np.array_equal(np.asarray(v), np.asarray(h.arrays()[k])), k
    assert h.keys() == g.keys() and h.edges() != [] and [
        (e.edge_id, e.kind, e.robust) for e in h.edges()] == [
        (e.edge_id, e.kind, e.robust) for e in g.edges()]
    assert all(set(h.edges_of(k)) == set(g.edges_of(k)) for k in g.keys())
    for graph in (g, h):
        graph.remove_edge("gps")
        graph.add_node(SubmapId("r3", 0), (1.0, 2.0, 0.0))
        graph.add_edge(SubmapId("r2", 0), SubmapId("r3", 0), (0, 1, 0), np.eye(3), edge_id="n")
    assert h.keys() == g.keys() and h.cost() == g.cost()
    assert set(h.edge_errors()) == set(g.edge_errors())


def test_neighbourhood_carries_ids_priors_kernels_and_fixes_the_boundary():
    g = PoseGraph()
    for k in range(6):
        g.add_node(k, (float(k), 0.0, 0.0))
    for k in range(5):
        g.add_edge(k, k + 1, (1.0, 0.0, 0.0), np.eye(3), edge_id=f"o{k}")
    g.add_edge(0, 3, (3.0, 0.0, 0.0), np.eye(3), kind="match", robust="cauchy", edge_id="m")
    g.add_prior(1, (1.0, 0.0, 0.0), np.eye(3), edge_id="p1")
    g.add_prior(5, (5.0, 0.0, 0.0), np.eye(3), edge_id="p5")
    g.set_fixed(2)
    sub = g.neighbourhood([1], depth=1)
    assert sorted(sub.keys()) == [0, 1, 2]
    assert set(sub.edge_errors()) == {"o0", "o1", "p1"}
    assert sub.is_fixed(0) and sub.is_fixed(2) and not sub.is_fixed(1)  # 0: edge to 3 leaves
    wide = g.neighbourhood([1], depth=2)
    assert sorted(wide.keys()) == [0, 1, 2, 3]
    assert wide.edge("m").robust.name == "cauchy" and wide.edge("m").kind == "match"
    assert set(wide.edges_of(3)) == {"o2", "m"} and wide.is_fixed(3)
    wide.set_pose(3, (3.0, 2.0, 0.0))  # the robust edge's cost is Cauchy's, the others' 0.5 chi2
    chi2 = wide.edge_errors()
    expected = 0.5 * np.log1p(chi2["m"]) + sum(0.5 * v for e, v in chi2.items() if e != "m")
    assert wide.cost() == pytest.approx(expected, rel=1e-12)
    new = wide.add_edge(0, 2, (2.0, 0.0, 0.0), np.eye(3))
    assert new not in g.edge_errors()
