"""A map whose submaps would overflow the builder's submap store is rendered as a window of
the submaps that fit, not refused (an agent's map at fleet scale)."""

from __future__ import annotations

import pytest

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from tests.support.synthetic_maps import make_submaps, make_world


def test_store_limit_shrinks_the_automatic_window():
    world = make_world(120.0, 120.0, seed=3)
    submaps, poses = make_submaps(world, 60, robots=4, seed=3)
    cells = sum(sm.shape[0] * sm.shape[1] for sm in submaps.values())
    limit_mb = 2 * cells / 3 / 2**20  # a third of what the whole map's grids take
    small = MapBuilder(BuilderOptions(store_limit_mb=limit_mb, use_gpu=False))
    gmap = small.render(submaps, poses)
    assert gmap.windowed and 0 < gmap.submaps < len(submaps)
    whole = MapBuilder(BuilderOptions(use_gpu=False)).render(submaps, poses)
    assert not whole.windowed and whole.submaps == len(submaps)
    assert gmap.r.size < whole.r.size


def test_an_asked_for_window_is_still_checked():
    world = make_world(120.0, 120.0, seed=3)
    submaps, poses = make_submaps(world, 60, robots=4, seed=3)
    tiny = MapBuilder(BuilderOptions(store_limit_mb=0.05, use_gpu=False))
    with pytest.raises(ValueError, match="store_limit_mb"):
        tiny.render(submaps, poses, window=(0.0, 0.0, 120.0, 120.0))
