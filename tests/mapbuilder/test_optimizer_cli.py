"""``magicmap optimize``: solves a file, writes g2o, prints the figures as JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import main
from agent.geometry import compose, relative
from agent.io.posegraph_files import read_posegraph, write_g2o
from agent.mapbuilder.optimizer import PoseGraph


def _noisy_file(tmp_path):
    rng = np.random.default_rng(0)
    truth = [np.zeros(3)]
    for k in range(1, 30):
        truth.append(compose(truth[-1], [1.0, 0.0, np.pi / 2 if k % 5 == 0 else 0.0]))
    g = PoseGraph()
    pose = truth[0]
    g.add_node(0, pose)
    for k in range(1, 30):
        z = relative(truth[k - 1], truth[k]) + rng.normal(0, 0.03, 3)
        pose = compose(pose, z)
        g.add_node(k, pose)
        g.add_edge(k - 1, k, z, np.diag([100.0, 100.0, 400.0]))
    for k in range(20, 30):
        g.add_edge(k - 20, k, relative(truth[k - 20], truth[k]), np.diag([100.0, 100.0, 400.0]))
    path = tmp_path / "in.g2o"
    write_g2o(g, path)
    return path


def test_optimize_json_and_output(tmp_path, capsys):
    src = _noisy_file(tmp_path)
    out = tmp_path / "out.g2o"
    assert main(["optimize", str(src), "--out", str(out), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert {"cost_before", "cost_after", "iterations", "seconds"} <= set(figures)
    assert figures["cost_after"] < 0.01 * figures["cost_before"]
    solved = read_posegraph(out)
    assert solved.cost() == pytest.approx(figures["cost_after"], rel=1e-9)
    np.testing.assert_array_equal(solved.pose(0), read_posegraph(src).pose(0))  # first held


def test_optimize_reports_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n")
    assert main(["optimize", str(bad)]) == 2
    assert "bad.g2o:2" in capsys.readouterr().err
