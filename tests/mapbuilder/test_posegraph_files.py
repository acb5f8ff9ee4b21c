"""g2o / TORO / iSAM readers and the g2o writer."""

from __future__ import annotations

import numpy as np
import pytest

from agent.io.posegraph_files import (
    PoseGraphFormatError,
    ReadReport,
    read_posegraph,
    write_g2o,
)
from agent.mapbuilder.optimizer import GraphError, PoseGraph

G2O = """VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1.0 0.1 0.2
VERTEX_SE2 2 2.0 0.3 0.4
EDGE_SE2 0 1 1.0 0.1 0.2 10 1 2 20 3 30
EDGE_SE2 1 2 1.0 0.2 0.2 11 0 0 21 0 31
EDGE_SE2 0 2 2.0 0.3 0.4 12 0.5 0 22 0 32
"""
# The same graph in TORO: information order I11 I12 I22 I33 I13 I23.
TORO = """VERTEX2 0 0 0 0
VERTEX2 1 1.0 0.1 0.2
VERTEX2 2 2.0 0.3 0.4
EDGE2 0 1 1.0 0.1 0.2 10 1 20 30 2 3
EDGE2 1 2 1.0 0.2 0.2 11 0 21 31 0 0
EDGE2 0 2 2.0 0.3 0.4 12 0.5 22 32 0 0
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _edges(g: PoseGraph):
    return sorted((e.key_i, e.key_j, tuple(np.round(e.z, 12)), tuple(np.round(
        e.information.ravel(), 12))) for e in g.edges() if not e.is_prior)


def test_g2o_and_toro_read_the_same_graph(tmp_path):
    rep = ReadReport()
    a = read_posegraph(_write(tmp_path, "a.g2o", G2O), rep)
    assert rep.format == "g2o"
    b = read_posegraph(_write(tmp_path, "a.graph", TORO), rep)
    assert rep.format == "toro"
    assert _edges(a) == _edges(b)
    np.testing.assert_array_equal(a.pose_array(), b.pose_array())
    info = a.edge(a.edges_of(0)[0] if a.edge(a.edges_of(0)[0]).key_j == 1
                  else a.edges_of(0)[1]).information
    np.testing.assert_array_equal(info, [[10, 1, 2], [1, 20, 3], [2, 3, 30]])


def test_g2o_round_trip_keeps_everything(tmp_path):
    g = read_posegraph(_write(tmp_path, "a.g2o", G2O))
    g.add_prior(2, (2.0, 0.25, 0.41), np.diag([1.0, 2.0, 3.0]))
    g.set_fixed(0)
    out = tmp_path / "out.g2o"
    write_g2o(g, out)
    h = read_posegraph(out)
    assert _edges(h) == _edges(g)
    np.testing.assert_array_equal(h.pose_array(), g.pose_array())
    assert h.is_fixed(0) and not h.is_fixed(1)
    assert h.num_priors == 1 and h.cost() == pytest.approx(g.cost(), rel=1e-14)


def test_isam_square_root_information_and_composed_initial_guess(tmp_path):
    text = ("ODOMETRY 0 1 1.0 0.0 0.5 2 0 0 3 0 4\n"
            "LANDMARK 1 7 0.5 0.5 1 0 1\n"
            "EDGE2 1 2 1.0 0.0 0.5 1 0.5 0 2 0 3\n"
            "EDGE2 0 2 1.5 1.0 1.0 1 0 0 1 0 1\n")
    rep = ReadReport()
    g = read_posegraph(_write(tmp_path, "a.txt", text), rep)
    assert rep.format == "isam" and rep.skipped == {"LANDMARK": 1}
    e01 = next(g.edge(e) for e in g.edges_of(0) if g.edge(e).key_j == 1)
    np.testing.assert_allclose(e01.information, np.diag([4.0, 9.0, 16.0]))
    e12 = next(g.edge(e) for e in g.edges_of(2) if g.edge(e).key_i == 1)
    r = np.array([[1, 0.5, 0], [0, 2, 0], [0, 0, 3.0]])
    np.testing.assert_allclose(e12.information, r.T @ r)
    # initial poses: dead reckoning along the file order
    np.testing.assert_allclose(g.pose(1), [1.0, 0.0, 0.5])
    c, s = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(g.pose(2), [1.0 + c, s, 1.0], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0\n", r":2: VERTEX_SE2 needs 4 numbers"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", r":2: duplicate vertex 0"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 x\n", r":2: EDGE_SE2 has a non-numeric"),
        ("VERTEX_SE2 0 0 0 0\nFOO 1 2\n", r":2: unknown record 'FOO'"),
        ("VERTEX_SE2 0.5 0 0 0\n", r":1: VERTEX_SE2 ids must be non-negative integers"),
        ("hello\n", "no 2D pose records"),
    ],
)
def test_malformed_lines_name_the_line(tmp_path, text, message):
    with pytest.raises(PoseGraphFormatError, match=message):
        read_posegraph(_write(tmp_path, "bad.g2o", text))


def test_bad_information_names_the_line_and_edge(tmp_path):
    text = G2O + "EDGE_SE2 1 0 1 0 0 -1 0 0 1 0 1\n"
    with pytest.raises(GraphError, match=r"bad.g2o:7: edge 1->0: .*not positive definite"):
        read_posegraph(_write(tmp_path, "bad.g2o", text))
    text = G2O + "EDGE_SE2 1 5 1 0 0 1 0 0 1 0 1\n"
    with pytest.raises(GraphError, match=r"bad.g2o:7: edge 1->5: unknown node 5"):
        read_posegraph(_write(tmp_path, "bad.g2o", text))


def test_real_files_read(datasets):
    root = datasets / "posegraph"
    m3500 = root / "vertigo/manhattan/originalDataset/g2o/manhattanOlson3500.g2o"
    isam = root / "isam/manhattanOlson3500.txt"
    if not (m3500.is_file() and isam.is_file()):
        pytest.fail(f"dataset files missing: {m3500}, {isam}", pytrace=False)
    a, b = read_posegraph(m3500), read_posegraph(isam)
    assert len(a) == len(b) == 3500 and a.num_edges == b.num_edges == 5598
    # same measurements; iSAM's 44.72 is a square-root information entry (44.72^2 = 2000)
    ea, eb = a.edge(0), b.edge(0)
    np.testing.assert_allclose(ea.z, eb.z, atol=1e-6)
    np.testing.assert_allclose(eb.information, np.diag([2000.0] * 3), rtol=1e-5)
