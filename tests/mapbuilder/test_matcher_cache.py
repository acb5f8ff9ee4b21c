"""The matcher's cache of target likelihoods stays within its bound of targets however many
it meets (a GCS matches thousands of submaps over a mission), keeps only the last few
distance maps, and gives the grids an uncached build gives."""

from __future__ import annotations

import numpy as np

from agent.mapbuilder.matcher import MatcherOptions, SubmapMatcher
from agent.mapbuilder.matcher.likelihood import build_likelihood, obstacle_distance
from tests.support.synthetic_maps import make_submaps, make_world


def test_likelihood_cache_stays_within_its_bound():
    world = make_world(80.0, 80.0, seed=5)
    submaps, _ = make_submaps(world, 24, robots=3, seed=5)
    opts = MatcherOptions()
    matcher = SubmapMatcher(opts, cache_size=8)
    for sm in submaps.values():  # asked for both sigmas: each new target adds two grids
        for sigma in (opts.blur_sigma_m, opts.refine_sigma_m):
            matcher.likelihood(sm, sigma)
        assert len(matcher._cache) <= 8  # noqa: SLF001
    held = [g for grids in matcher._cache.values() for g in grids.values()]  # noqa: SLF001
    assert len(held) == 2 * 8 and all(g.values.dtype == np.uint8 for g in held)
    assert len(matcher._distances) <= SubmapMatcher.DISTANCE_MAPS  # noqa: SLF001
    # the same values as a grid built alone from its own distance map
    sm = list(submaps.values())[3]
    for sigma in (opts.blur_sigma_m, opts.refine_sigma_m, 0.5):
        want = build_likelihood(sm, sigma, opts.occupied_threshold,
                                obstacle_distance(sm, opts.occupied_threshold))
        assert np.array_equal(matcher.likelihood(sm, sigma).values, want.values)
    # and the cache still serves: the newest target's grid comes back without a rebuild
    last = list(submaps.values())[-1]
    assert matcher.likelihood(last, opts.refine_sigma_m) is \
        matcher.likelihood(last, opts.refine_sigma_m)
