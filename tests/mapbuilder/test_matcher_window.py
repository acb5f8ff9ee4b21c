"""The uncertainty window: sized by the covariance within base and cap; the matcher searches it."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from agent.geometry import compose, relative, wrap_angle
from agent.mapbuilder.matcher import MatcherOptions, SearchWindow, SubmapMatcher
from agent.mapbuilder.matcher.gaussian import PosePrior
from agent.mapbuilder.matcher.window import UncertaintyWindowOptions, uncertainty_window
from protocol.submap import SubmapId
from tests.support.synthetic_scans import Laser, build_submap, free_start, make_world, straight_path

_build = partial(build_submap, laser=Laser(beams=271))
BASE = SearchWindow()  # +-5 m, +-30 deg in 9 steps (7.5 deg apart)
CAP = SearchWindow(half_x_m=12.0, half_y_m=12.0, half_theta_deg=60.0, angles=17)


def test_a_tight_covariance_keeps_the_base_window():
    w = uncertainty_window(BASE, np.diag([0.1**2, 0.1**2, 0.01**2]),
                           UncertaintyWindowOptions(sigmas=3.0, cap=CAP))
    assert w == BASE


def test_the_window_spans_the_sigmas_of_the_widest_axis_and_keeps_the_angle_step():
    cov = np.diag([3.0**2, 1.0**2, np.radians(15.0) ** 2])
    cov[:2, :2] = [[5.0, 4.0], [4.0, 5.0]]  # eigenvalues 9 and 1: widest sigma 3 m, diagonal
    w = uncertainty_window(BASE, cov, UncertaintyWindowOptions(sigmas=3.0, cap=CAP))
    assert w.half_x_m == pytest.approx(9.0) and w.half_y_m == pytest.approx(9.0)
    assert w.half_theta_deg == pytest.approx(45.0)
    step = 2 * w.half_theta_deg / (w.angles - 1)
    assert step <= 7.5 + 1e-9  # no coarser than the base window's steps


@pytest.mark.parametrize("cov", [np.diag([1e4, 1e4, 10.0]), np.full((3, 3), np.nan),
                                 np.diag([-1.0, 1.0, 1.0])])
def test_huge_or_broken_covariances_give_the_cap(cov):
    w = uncertainty_window(BASE, cov, UncertaintyWindowOptions(sigmas=3.0, cap=CAP))
    assert (w.half_x_m, w.half_y_m, w.half_theta_deg) == (12.0, 12.0, 60.0)
    assert w.angles >= 17


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="sigmas"):
        UncertaintyWindowOptions(sigmas=0.0)


def test_the_matcher_finds_a_pose_beyond_its_window_only_in_the_wider_one():
    """A source 8 m and 10 deg from the guess: outside +-5 m, inside a 12 m window."""
    world = make_world(1)
    rng = np.random.default_rng(3)
    p = free_start(world, rng)
    a = _build(world, straight_path(p, spacing_m=0.5), SubmapId("a", 0), seed=1)
    q = compose(p, [0.6, 0.3, 0.2])
    b = _build(world, straight_path(q, spacing_m=0.5, turn_rad=0.3), SubmapId("b", 0), seed=2,
               pose_noise=(0.005, 0.001))
    truth = relative(p, q)
    guess = compose(truth, [6.5, -4.5, np.radians(10.0)])  # 7.9 m off
    matcher = SubmapMatcher(MatcherOptions(use_gpu=False))
    wide = uncertainty_window(matcher.options.window, np.diag([3.0**2, 3.0**2, 0.1**2]),
                              UncertaintyWindowOptions(sigmas=3.0, cap=CAP))
    narrow = matcher.match(b, a, PosePrior(guess, source="poses"))
    found = matcher.match(b, a, PosePrior(guess, source="poses"), window=wide)
    err = relative(truth, found.pose)
    assert np.hypot(err[0], err[1]) < 0.15 and abs(wrap_angle(err[2])) < np.radians(1.0)
    far = relative(truth, narrow.pose)
    assert np.hypot(far[0], far[1]) > 1.0  # the fixed window cannot reach it
