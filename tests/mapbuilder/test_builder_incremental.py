"""Incremental tiles and the sliding window: a cached frame equals a full render."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from protocol.submap import Submap, SubmapId
from tests.support.synthetic_maps import make_submaps, make_world


@pytest.fixture(scope="module")
def scene():
    world = make_world(40, 30, seed=5)
    return make_submaps(world, 9, robots=2, seed=5)


def _moved(poses, keys, dx):
    out = dict(poses)
    for k in keys:
        out[k] = poses[k] + np.array([dx, -dx, 0.03])
    return out


def _revised(sm: Submap, old: int, new: int) -> Submap:
    """The next revision of ``sm`` with its cells of value ``old`` set to ``new``."""
    return Submap(id=sm.id, resolution=sm.resolution, origin=sm.origin,
                  occupancy=np.where(sm.occupancy == old, new, sm.occupancy).astype(np.uint8),
                  vertical=sm.vertical, stamp=sm.stamp, revision=sm.revision + 1)


def _check_incremental(use_gpu: bool, submaps, poses):
    b = MapBuilder(use_gpu=use_gpu)
    b.render(submaps, poses)
    keys = sorted(submaps)[3:5]
    moved = _moved(poses, keys, 0.6)
    inc = b.render(submaps, moved)
    assert 0 < b.stats.tiles_fused < b.stats.tiles_total
    full = MapBuilder(use_gpu=use_gpu).render(submaps, moved)
    for c in "rgb":
        np.testing.assert_array_equal(inc.channel(c), full.channel(c), err_msg=c)
    # a move under the threshold redraws nothing and keeps the drawn pose
    tiny = dict(moved)
    tiny[keys[0]] = moved[keys[0]] + np.array([0.005, 0.0, 0.0])
    again = b.render(submaps, tiny)
    assert b.stats.tiles_fused == 0
    np.testing.assert_array_equal(again.r, inc.r)
    # a new revision of a grid, and a submap taken away
    k = keys[1]
    changed = dict(submaps) | {k: _revised(submaps[k], 0, 250)}
    del changed[sorted(submaps)[0]]
    inc = b.render(changed, moved)
    full = MapBuilder(use_gpu=use_gpu).render(changed, moved)
    for c in "rgb":
        np.testing.assert_array_equal(inc.channel(c), full.channel(c), err_msg=c)


def test_incremental_equals_full_numpy(scene):
    _check_incremental(False, *scene)


@pytest.mark.gpu
def test_incremental_equals_full_shader(gpu, scene):
    _check_incremental(True, *scene)


def test_sliding_window_bounded_and_consistent(scene):
    submaps, poses = scene
    full = MapBuilder(use_gpu=False).render(submaps, poses)
    opts = BuilderOptions(memory_limit_mb=(512 * 512 * 26) / 2**20, chunk_tiles=4)
    b = MapBuilder(opts, use_gpu=False)
    win = b.render(submaps, poses)
    assert win.windowed and win.r.size <= 512 * 512 < full.r.size
    assert win.submaps <= full.submaps
    # the window is the same cells as the full map (same lattice, same winners)
    x0, y0, _, _ = win.bounds()
    c0 = round((x0 - full.origin[0]) / 0.1)
    r0 = round((y0 - full.origin[1]) / 0.1)
    crop = full.r[r0:r0 + win.shape[0], c0:c0 + win.shape[1]]
    inner = np.s_[8:-8, 8:-8]  # the blur's reach (8 cells) aside
    np.testing.assert_array_equal(win.r, crop)
    np.testing.assert_array_equal(win.g[inner],
                                  full.g[r0:r0 + win.shape[0], c0:c0 + win.shape[1]][inner])
    with pytest.raises(ValueError, match="memory_limit_mb"):
        b.render(submaps, poses, window=(0, 0, 500, 500))
    part = b.render(submaps, poses, window=(10.0, 10.0, 20.0, 15.0))
    assert part.windowed and part.bounds()[0] <= 10.0 and part.bounds()[2] >= 20.0


def _equal_to_full(inc, submaps, poses, options=None):
    full = MapBuilder(options, use_gpu=True).render(submaps, poses)
    for c in "rgb":
        np.testing.assert_array_equal(inc.channel(c), full.channel(c), err_msg=c)


@pytest.mark.gpu
@pytest.mark.parametrize("age_weight", [None, 2.0])  # the default, and age deciding often
def test_shader_walks_only_what_changed(gpu, scene, age_weight):
    # new submaps: every redrawn tile starts from the frame and walks only the new entries
    submaps, poses = scene
    keys = sorted(submaps)
    opts = BuilderOptions() if age_weight is None else \
        BuilderOptions(age_weight_m2_per_s=age_weight)
    b = MapBuilder(opts, use_gpu=True)
    first = {k: submaps[k] for k in keys[:-2]}
    b.render(first, poses)
    inc = b.render(submaps, poses)
    assert b.stats.extra["from_frame"] == b.stats.tiles_fused > 0
    _equal_to_full(inc, submaps, poses, opts)
    # a submap moved far: tiles it had won walk their whole lists, the rest only its entries
    moved = _moved(poses, [keys[-1]], 3.0)
    inc = b.render(submaps, moved)
    assert 0 < b.stats.extra["from_frame"] < b.stats.tiles_fused
    _equal_to_full(inc, submaps, moved, opts)
    # taken away and put back, and a new revision of another
    del first[keys[1]]
    inc = b.render(first, moved)
    _equal_to_full(inc, first, moved, opts)
    k = keys[2]
    again = dict(submaps) | {k: _revised(submaps[k], 255, 0)}
    inc = b.render(again, moved)
    _equal_to_full(inc, again, moved, opts)


@pytest.mark.gpu
def test_shader_walk_from_the_frame_keeps_ties_to_the_lower_id(gpu, scene):
    # copies of one submap under other ids cost exactly the same everywhere: the lowest id
    # wins, also when it arrives after the frame was drawn from a higher one (which renumbers
    # every submap after it)
    submaps, poses = scene
    base = submaps[sorted(submaps)[4]]
    pose = poses[base.id]

    def copy(robot: str, seq: int, value: int) -> Submap:
        occ = np.where(base.occupancy != 128, value, 128).astype(np.uint8)
        return Submap(id=SubmapId(robot, seq), resolution=base.resolution, origin=base.origin,
                      occupancy=occ, vertical=base.vertical, stamp=base.stamp)

    late, early = copy("r9", 5, 251), copy("r0", 1, 5)  # |R - 128| alike: equal costs
    both = {late.id: late, early.id: early}
    at = {k: pose for k in both}
    for drawn_first in (late, early):
        b = MapBuilder(use_gpu=True)
        b.render({drawn_first.id: drawn_first}, {drawn_first.id: pose})
        inc = b.render(both, at)
        assert b.stats.extra["from_frame"] == b.stats.tiles_fused > 0
        assert set(np.unique(inc.r)) == {5, 128}  # every known cell is the early copy's
        _equal_to_full(inc, both, at)
