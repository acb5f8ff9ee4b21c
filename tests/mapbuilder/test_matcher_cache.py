"""The matcher's cache of target likelihoods stays within its entry bound however many
targets it meets (a GCS matches thousands of submaps over a mission)."""

from __future__ import annotations

from agent.mapbuilder.matcher import MatcherOptions, SubmapMatcher
from tests.support.synthetic_maps import make_submaps, make_world


def test_likelihood_cache_stays_within_its_bound():
    world = make_world(80.0, 80.0, seed=5)
    submaps, _ = make_submaps(world, 24, robots=3, seed=5)
    opts = MatcherOptions()
    matcher = SubmapMatcher(opts, cache_size=8)
    for sm in submaps.values():  # each new target adds a grid and its distance map
        for sigma in (opts.blur_sigma_m, opts.refine_sigma_m):
            matcher.likelihood(sm, sigma)
        assert len(matcher._cache) <= 8  # noqa: SLF001
    # and the cache still serves: the newest target's grid comes back without a rebuild
    last = list(submaps.values())[-1]
    assert matcher.likelihood(last, opts.refine_sigma_m) is \
        matcher.likelihood(last, opts.refine_sigma_m)
