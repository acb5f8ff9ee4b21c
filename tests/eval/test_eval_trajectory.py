"""Absolute trajectory error with and without SE(2) alignment."""

from __future__ import annotations

import numpy as np
import pytest

from agent.eval.trajectory import absolute_trajectory_error, align_se2, fleet_ate
from agent.geometry import compose
from agent.sim import FleetSimulator, load_scenario


def test_align_se2_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (50, 3))
    T = np.array([3.0, -1.5, 0.8])
    moved = compose(T, pts)
    np.testing.assert_allclose(align_se2(pts, moved), T, atol=1e-9)


def test_ate_without_alignment_sees_an_offset_and_with_alignment_removes_it():
    t = np.linspace(0, 10, 30)
    truth = np.stack([t, np.sin(t), np.zeros_like(t)], axis=-1)
    est = compose(np.array([0.5, 0.0, 0.0]), truth)      # the whole map 0.5 m east
    raw = absolute_trajectory_error(t, est, lambda s: truth, align=False)
    aligned = absolute_trajectory_error(t, est, lambda s: truth, align=True)
    assert raw.rmse == pytest.approx(0.5) and raw.max == pytest.approx(0.5)
    assert aligned.rmse == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(aligned.alignment, [-0.5, 0, 0], atol=1e-9)


def test_fleet_ate_uses_one_alignment_for_all_robots():
    sc = load_scenario("small")
    gt = FleetSimulator(sc).ground_truth
    st = np.linspace(0, 60, 40)
    T = np.array([1.0, 2.0, 0.1])
    estimates = {n: (st, compose(T, gt.pose(n, st))) for n in sc.robot_names}
    # r2 also drifts 0.3 m north: only it should carry error after the common alignment.
    estimates["r2"] = (st, estimates["r2"][1] + np.array([0.0, 0.3, 0.0]))
    whole, per = fleet_ate(estimates, gt, align=True)
    assert set(per) == {"r1", "r2", "r3"}
    assert per["r2"].rmse > per["r1"].rmse
    assert whole.n == 120
    unaligned, _ = fleet_ate(estimates, gt, align=False)
    assert unaligned.rmse > 2.0
