"""Branch and bound agrees with the exhaustive search; the matcher recovers true poses."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from agent.geometry import compose, relative, wrap_angle
from agent.mapbuilder.matcher import MatcherOptions, SearchWindow, build_problem, correlate_numpy
from agent.mapbuilder.matcher.branch_bound import BranchAndBound, exhaustive_best
from agent.mapbuilder.matcher.gaussian import PosePrior
from agent.mapbuilder.matcher.likelihood import build_likelihood, source_points
from agent.mapbuilder.matcher.matcher import SubmapMatcher
from protocol.submap import SubmapId
from tests.support.synthetic_scans import (
    Laser,
    build_submap,
    free_start,
    make_corridor_world,
    make_world,
    straight_path,
)

# a 271-beam laser keeps the test submaps realistic and twice as quick to ray cast
_build = partial(build_submap, laser=Laser(beams=271))


@pytest.fixture(scope="module")
def pairs():
    world = make_world(1)
    out = []
    for seed in range(3):
        rng = np.random.default_rng(seed + 10)
        p = free_start(world, rng)
        q = compose(p, [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.4, 0.4)])
        a = _build(world, straight_path(p, spacing_m=0.5), SubmapId("a", seed), seed=seed)
        b = _build(world, straight_path(q, spacing_m=0.5, turn_rad=0.4), SubmapId("b", seed),
                         seed=seed + 100, pose_noise=(0.005, 0.001))
        out.append((a, b, relative(p, q), rng))
    return out


@pytest.mark.parametrize("with_prior", [False, True])
def test_branch_and_bound_finds_the_exhaustive_optimum(pairs, with_prior):
    window = SearchWindow()
    for a, b, gt, rng in pairs:
        guess = gt + np.array([rng.normal(0, 1.5), rng.normal(0, 1.5), rng.normal(0, 0.1)])
        prior = PosePrior(guess, np.diag([1.5**2, 1.0**2, 0.1**2])) if with_prior else None
        like = build_likelihood(a, 0.25, 160)
        th = guess[2] + np.array(window.angle_offsets())
        tr = np.stack([np.zeros_like(th), np.zeros_like(th), th], axis=-1)
        problem = build_problem(source_points(b, 160, 20000), like, guess[:2], tr,
                                *window.half_cells(a.resolution))
        ex = exhaustive_best(problem, correlate_numpy(problem), prior, 0.01)
        bb = BranchAndBound(problem).search(prior, 0.01)
        assert bb.value == pytest.approx(ex.value, abs=1e-9)
        assert (bb.t, bb.j, bb.i) == (ex.t, ex.j, ex.i)
        assert bb.lookups < 0.02 * ex.lookups  # "far less work"


def test_prior_box_bound_is_an_upper_bound():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    prior = PosePrior(np.array([0.3, -0.2, 0.1]), a @ a.T + 0.1 * np.eye(3))
    x0, y0 = rng.uniform(-2, 2, 200), rng.uniform(-2, 2, 200)
    x1, y1 = x0 + rng.uniform(0, 1, 200), y0 + rng.uniform(0, 1, 200)
    th = rng.uniform(-1, 1, 200)
    bound = prior.max_log_over_box(x0, x1, y0, y1, th)
    u, v = rng.uniform(size=(2, 50, 200))
    poses = np.stack([x0 + u * (x1 - x0), y0 + v * (y1 - y0), np.broadcast_to(th, u.shape)], -1)
    assert (prior.log_density(poses) <= bound + 1e-12).all()


@pytest.mark.parametrize("method", ["branch_bound", "exhaustive"])
def test_matcher_recovers_ground_truth(pairs, method):
    matcher = SubmapMatcher(MatcherOptions(method=method, use_gpu=False))
    for a, b, gt, rng in pairs[:2]:
        guess = gt + np.array([rng.normal(0, 1.5), rng.normal(0, 1.5), rng.normal(0, 0.15)])
        r = matcher.match(b, a, PosePrior(guess, np.diag([2.0**2, 2.0**2, 0.2**2])))
        err = r.pose - gt
        assert np.hypot(err[0], err[1]) < 0.10
        assert abs(np.degrees(wrap_angle(err[2]))) < 1.0
        assert r.proposed and r.eigen_ratio > 0.3
        assert r.runner_up_nats < -3.0
        np.testing.assert_allclose(r.information @ r.covariance, np.eye(3), atol=1e-6)
        if method == "exhaustive":
            assert r.surface is not None and r.surface.shape == (9, 101, 101)
            assert np.hypot(*(r.peaks[0].pose[:2] - gt[:2])) < 0.6


def test_corridor_match_is_penalised():
    world = make_corridor_world()
    p = np.array([30.0, 3.5, 0.0])
    q = compose(p, [2.0, 0.1, 0.05])
    a = _build(world, straight_path(p, spacing_m=0.5), SubmapId("a", 0), seed=1)
    b = _build(world, straight_path(q, spacing_m=0.5), SubmapId("b", 0), seed=2)
    matcher = SubmapMatcher(MatcherOptions(method="branch_bound", use_gpu=False))
    r = matcher.match(b, a, PosePrior(relative(p, q) + [1.0, 0.0, 0.0],
                                      np.diag([3.0**2, 3.0**2, 0.2**2])))
    assert r.eigen_ratio < 0.05
    assert r.runner_up_nats > -3.0  # the survey sees other, equally good shifts along it
    assert not r.proposed
    assert r.reason.startswith("low_score")


def test_mismatched_resolutions_are_refused(pairs):
    a, b, _, _ = pairs[0]
    coarse = _build(make_world(1), straight_path(np.array([10.0, 10.0, 0.0])),
                          SubmapId("c", 0), resolution=0.2)
    with pytest.raises(ValueError, match="m cells"):
        SubmapMatcher().match(coarse, a)


@pytest.mark.gpu
def test_gpu_exhaustive_matcher_agrees_with_branch_and_bound(gpu, pairs):
    a, b, gt, _ = pairs[2]
    prior = PosePrior(gt + [0.6, -0.4, 0.05], np.diag([2.0**2, 2.0**2, 0.2**2]))
    on_gpu = SubmapMatcher(MatcherOptions(method="exhaustive")).match(b, a, prior)
    bb = SubmapMatcher(MatcherOptions(method="branch_bound", use_gpu=False)).match(b, a, prior)
    assert on_gpu.method == "exhaustive-gpu" and bb.method == "branch_bound"
    np.testing.assert_allclose(on_gpu.pose, bb.pose, atol=1e-9)
    assert on_gpu.surface is not None and bb.surface is None
    # auto on lavapipe picks branch and bound (same optimum, far less work)
    if gpu.is_cpu:
        assert SubmapMatcher().match(b, a, prior).method == "branch_bound"
