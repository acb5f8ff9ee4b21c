"""A growing fleet's map in a sliding window: the window stays put as submaps arrive from every
robot, each render redraws only the tiles of new and moved submaps, and every frame equals a
full render of the same cells (a broken invalidation is caught)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from tests.support.synthetic_maps import make_submaps, make_world

OPTS = BuilderOptions(memory_limit_mb=(512 * 512 * 26) / 2**20, chunk_tiles=4, use_gpu=False)


@pytest.fixture(scope="module")
def fleet():
    world = make_world(120.0, 120.0, seed=11)
    return make_submaps(world, 36, robots=4, seed=11)


def _frames(submaps, poses):
    """(submaps, poses) of a fleet growing two submaps at a time (newest stamps last), with
    two earlier submaps moved 3.6 m (an optimisation's correction) at every step."""
    order = sorted(submaps, key=lambda k: submaps[k].stamp)
    rng = np.random.default_rng(3)
    cur = dict(poses)
    for n in range(24, len(order) + 1, 2):
        have = order[:n]
        for i in rng.choice(n - 2, size=2, replace=False).tolist():
            cur[have[i]] = cur[have[i]] + np.array([3.0, -2.0, 0.05])
        yield {k: submaps[k] for k in have}, {k: cur[k].copy() for k in have}


def _check(builder: MapBuilder, submaps, poses) -> list[tuple]:
    origins = []
    for subs, ps in _frames(submaps, poses):
        inc = builder.render(subs, ps)
        assert inc.windowed
        origins.append((inc.origin, builder.stats.tiles_fused, builder.stats.tiles_total))
        x0, y0, x1, y1 = inc.bounds()
        e = OPTS.resolution / 2
        full = MapBuilder(OPTS).render(subs, ps, window=(x0 + e, y0 + e, x1 - e, y1 - e))
        np.testing.assert_allclose(full.origin, inc.origin)
        for c in "rgb":
            np.testing.assert_array_equal(inc.channel(c), full.channel(c), err_msg=c)
    return origins


def test_window_stays_and_incremental_equals_full(fleet):
    origins = _check(MapBuilder(OPTS), *fleet)
    kept = [cur for prev, cur in zip(origins, origins[1:], strict=False)
            if np.allclose(prev[0], cur[0])]
    # the window stayed for most renders, and those redrew only part of it
    assert len(kept) >= len(origins) // 2
    assert all(0 < fused < total for _, fused, total in kept)


def test_a_broken_invalidation_is_caught(fleet, monkeypatch):
    """Forgetting the old footprints of moved submaps leaves stale cells: the check fails."""
    real = MapBuilder._dirty_tiles

    def forgetful(self, frame, ids, drawn, poses, region):
        dirty, changed, keep = real(self, frame, ids, drawn, poses, region)
        return np.zeros_like(dirty), changed, keep

    monkeypatch.setattr(MapBuilder, "_dirty_tiles", forgetful)
    with pytest.raises(AssertionError):
        _check(MapBuilder(OPTS), *fleet)
