"""The exhaustive correlation: shader == NumPy reference, and the reference == first principles."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from agent.geometry import compose, relative, transform_points
from agent.mapbuilder.matcher import (
    SearchWindow,
    build_likelihood,
    build_problem,
    correlate_numpy,
)
from agent.mapbuilder.matcher.likelihood import source_points
from protocol.submap import SubmapId
from tests.support.synthetic_scans import (
    Laser,
    build_submap,
    free_start,
    make_world,
    straight_path,
)

# a 271-beam laser keeps the test submaps realistic and twice as quick to ray cast
_build = partial(build_submap, laser=Laser(beams=271))


@pytest.fixture(scope="module")
def pair():
    world = make_world(3)
    rng = np.random.default_rng(5)
    p = free_start(world, rng)
    q = compose(p, [1.2, -0.7, 0.25])
    a = _build(world, straight_path(p, spacing_m=0.5), SubmapId("a", 0), seed=1)
    b = _build(world, straight_path(q, spacing_m=0.5, turn_rad=0.3), SubmapId("b", 0), seed=2)
    return a, b, relative(p, q)


def _problem(a, b, gt, window=None, shifts=((0.0, 0.0),)):
    window = window or SearchWindow()
    like = build_likelihood(a, 0.2, 160)
    pts = source_points(b, 160, 20000)
    hx, hy = window.half_cells(a.resolution)
    tr = np.array([[ox, oy, gt[2] + d] for d in window.angle_offsets() for ox, oy in shifts])
    return build_problem(pts, like, (gt[0] + 0.37, gt[1] - 0.23), tr, hx, hy), like, pts


@pytest.mark.gpu
def test_shader_equals_numpy_reference_on_full_window(gpu, pair):
    from agent.mapbuilder.matcher.exhaustive import GpuCorrelator

    a, b, gt = pair
    problem, _, _ = _problem(a, b, gt)
    assert problem.shape == (9, 101, 101)
    ref = correlate_numpy(problem).astype(np.float64)
    got = GpuCorrelator(gpu).correlate(problem).astype(np.float64)
    assert ref.max() > 0
    rel = np.abs(got - ref).max() / ref.max()
    assert rel <= 1e-4


@pytest.mark.gpu
def test_shader_handles_odd_window_and_subcell_shifts(gpu, pair):
    from agent.mapbuilder.matcher.exhaustive import GpuCorrelator

    a, b, gt = pair
    window = SearchWindow(half_x_m=1.7, half_y_m=0.4, half_theta_deg=2.0, angles=3)
    problem, _, _ = _problem(a, b, gt, window, shifts=((0.0, 0.0), (0.05, 0.0), (0.0, 0.05)))
    assert problem.shape == (9, 9, 35)
    np.testing.assert_array_equal(GpuCorrelator(gpu).correlate(problem), correlate_numpy(problem))


def test_reference_equals_direct_lookup(pair):
    """Each surface cell is the sum of the likelihood under the points moved by its pose."""
    a, b, gt = pair
    problem, like, pts = _problem(a, b, gt, SearchWindow(half_x_m=1.0, half_y_m=1.0, angles=5))
    surface = correlate_numpy(problem)
    rng = np.random.default_rng(0)
    h, w = like.values.shape
    t_count, ny, nx = problem.shape
    for t, j, i in zip(rng.integers(0, t_count, 20), rng.integers(0, ny, 20),
                       rng.integers(0, nx, 20), strict=True):
        q = transform_points(problem.pose_of(t, j, i), pts)
        col = np.floor((q[:, 0] - like.origin[0]) / like.resolution).astype(int)
        row = np.floor((q[:, 1] - like.origin[1]) / like.resolution).astype(int)
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        direct = int(like.values[row[ok], col[ok]].astype(np.int64).sum())
        # a point exactly on a cell border may round either way; allow one cell's worth
        assert abs(int(surface[t, j, i]) - direct) <= 255


def test_true_pose_scores_near_the_top(pair):
    a, b, gt = pair
    problem, _, _ = _problem(a, b, gt, SearchWindow(half_x_m=2.0, half_y_m=2.0, angles=1,
                                                    half_theta_deg=0.0))
    surface = correlate_numpy(problem)
    t, j, i = np.unravel_index(np.argmax(surface), surface.shape)
    best = problem.pose_of(t, j, i)
    assert np.hypot(*(best[:2] - gt[:2])) < 0.15


def test_bad_points_are_refused():
    from agent.mapbuilder.matcher.likelihood import LikelihoodGrid

    like = LikelihoodGrid(np.zeros((4, 4), np.uint8), (0.0, 0.0), 0.1, 0.1)
    with pytest.raises(ValueError, match="finite"):
        build_problem(np.array([[np.nan, 0.0]]), like, (0.0, 0.0), np.zeros((1, 3)), 1, 1)


def test_one_correlator_however_many_threads_ask_first(gpu, monkeypatch):
    """A live robot opens the correlator before its scans flow while its first matching pass
    may already ask for it in a worker thread: both get one correlator, built once."""
    from concurrent.futures import ThreadPoolExecutor

    from agent.mapbuilder.matcher import exhaustive

    monkeypatch.setattr(exhaustive, "_correlator", None)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda _: exhaustive.gpu_correlator(), range(4)))
    assert got[0] is not None and all(g is got[0] for g in got)
