"""The Kümmerle relations metric on hand-built cases with known values."""

from __future__ import annotations

import numpy as np
import pytest

from agent.eval.relations import match_stamps, read_relations, relations_error
from agent.geometry import compose, relative


def _write(tmp_path, rows):
    path = tmp_path / "x.relations"
    path.write_text("\n".join(" ".join(f"{v:.6f}" for v in r) for r in rows) + "\n")
    return path


def _square():
    # Robot drives a 2 m square, a pose every 1 s.
    poses = np.array([[0, 0, 0], [2, 0, np.pi / 2], [2, 2, np.pi], [0, 2, -np.pi / 2]], float)
    return np.arange(4.0) + 100.0, poses


def test_perfect_estimate_scores_zero(tmp_path):
    stamps, truth = _square()
    rows = []
    for i, j in [(0, 1), (1, 2), (0, 3), (2, 3)]:
        d = relative(truth[i], truth[j])
        rows.append([stamps[i], stamps[j], d[0], d[1], 0, 0, 0, d[2]])
    rel = read_relations(_write(tmp_path, rows))
    # Any global frame: rotate and shift the whole estimate.
    moved = compose(np.array([5.0, -3.0, 0.7]), truth)
    res = relations_error(stamps, moved, rel)
    assert res.n == 4 and res.unmatched == 0
    # The file holds 6 decimals, so "zero" is zero to about 1e-6.
    assert res.trans_mean == pytest.approx(0, abs=2e-6)
    assert res.rot_mean == pytest.approx(0, abs=2e-6)


def test_known_errors_give_known_mean_and_std(tmp_path):
    """Two relations, one estimated 0.1 m long, the other 0.3 m long and 2 deg off: the
    translational errors are 0.1 and 0.3 (mean 0.2, std 0.1), rotational 0 and 2 deg."""
    stamps = np.array([0.0, 1.0, 2.0])
    est = np.array([[0, 0, 0], [1.1, 0, 0], [1.1, 0, np.radians(2.0)]])
    # Relation 0->1: truth 1 m ahead, estimate 1.1 m. Relation 1->2: truth 0.3 m back, the
    # estimate turned 2 deg on the spot; error = inverse(truth) (+) estimate = (0.3, 0, 2 deg).
    rows = [[0.0, 1.0, 1.0, 0, 0, 0, 0, 0.0],
            [1.0, 2.0, -0.3, 0, 0, 0, 0, 0.0]]
    res = relations_error(stamps, est, read_relations(_write(tmp_path, rows)))
    assert res.trans_errors.tolist() == pytest.approx([0.1, 0.3])
    assert res.trans_mean == pytest.approx(0.2)
    assert res.trans_std == pytest.approx(0.1)
    assert res.rot_mean_deg == pytest.approx(1.0)
    assert res.rot_std_deg == pytest.approx(1.0)
    assert res.trans_sq_mean == pytest.approx((0.01 + 0.09) / 2)


def test_stamps_match_within_tolerance_only(tmp_path):
    stamps, truth = _square()
    rows = [[stamps[0] + 0.0008, stamps[1] - 0.0004, 2, 0, 0, 0, 0, np.pi / 2],
            [stamps[0] + 0.002, stamps[1], 2, 0, 0, 0, 0, np.pi / 2]]
    res = relations_error(stamps, truth, read_relations(_write(tmp_path, rows)))
    assert res.n == 1 and res.unmatched == 1
    assert match_stamps(stamps, np.array([99.0, 101.0005, 103.0]), 1e-3).tolist() == [-1, 1, 3]


def test_bad_relations_file_names_the_line(tmp_path):
    path = tmp_path / "bad.relations"
    path.write_text("1 2 0 0 0 0 0 0\n1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.relations:2: expected 8 fields"):
        read_relations(path)
    path.write_text("1 2 0 0 0 0 0 x\n")
    with pytest.raises(ValueError, match=r":1: not a number"):
        read_relations(path)
    with pytest.raises(ValueError, match="3 stamps but 2 poses"):
        relations_error(np.zeros(3), np.zeros((2, 3)), read_relations(_write(tmp_path, [])))
