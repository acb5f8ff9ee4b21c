"""The builder's submap store holds a bounded working set: a render whose tiles read more
grids than ``resident_limit_mb`` draws them in batches, and the map is the same as with the
whole map resident (docs/builder.md, "Windows and memory")."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from agent.mapbuilder.builder.batches import morton
from tests.support.synthetic_maps import make_submaps, make_world


@pytest.fixture(scope="module")
def fleet():
    world = make_world(240.0, 240.0, seed=3)
    return make_submaps(world, 60, robots=6, seed=3)


def _pools_held(builder: MapBuilder) -> list[int]:
    """Bytes of each bounded pool of the builder's store (the index pairs apart)."""
    store = builder._store  # noqa: SLF001
    return [c * u for c, u, lim in zip(store.cap, store.sink.unit_bytes, store.soft,
                                      strict=True) if lim < 1 << 40]


def _same(a, b) -> None:
    for c in "rgb":
        np.testing.assert_array_equal(a.channel(c), b.channel(c), err_msg=c)


def _check(use_gpu: bool, submaps, poses) -> None:
    ids = sorted(submaps)
    cells = sum(sm.shape[0] * sm.shape[1] for sm in submaps.values())
    limit_mb = 2 * cells / 3 / 2**20  # a third of the grids the map reads
    small = MapBuilder(BuilderOptions(resident_limit_mb=limit_mb), use_gpu=use_gpu)
    whole = MapBuilder(use_gpu=use_gpu)
    bound = limit_mb * 2**20
    # the fleet's submaps arrive a few at a time: every incremental frame equals the one of a
    # builder holding every grid, and the store never holds more than its bound
    for n in range(10, len(ids) + 1, 10):
        have = {k: submaps[k] for k in ids[:n]}
        _same(small.render(have, poses), whole.render(have, poses))
        assert max(_pools_held(small)) <= bound
    # a full render (frame dropped) is drawn in batches, and equals the whole-store one
    small.invalidate()
    whole.invalidate()
    _same(small.render(submaps, poses), whole.render(submaps, poses))
    assert small.stats.extra["batches"] > 2
    assert whole.stats.extra["batches"] == 1
    assert max(_pools_held(small)) <= bound
    # and a loop closure moving half the map redraws through the bounded store as well
    moved = {k: p + (np.array([0.3, -0.2, 0.01]) if i % 2 else 0) for i, (k, p) in
             enumerate(sorted(poses.items()))}
    _same(small.render(submaps, moved), whole.render(submaps, moved))
    assert max(_pools_held(small)) <= bound


def test_bounded_store_numpy(fleet):
    _check(False, *fleet)


@pytest.mark.gpu
def test_bounded_store_shader(gpu, fleet):
    _check(True, *fleet)


def test_morton_keys_interleave_bits():
    x = np.array([0, 1, 0, 1, 2, 3, 65535])
    y = np.array([0, 0, 1, 1, 0, 3, 65535])
    assert morton(x, y).tolist() == [0, 1, 2, 3, 4, 15, 2**32 - 1]


def test_a_new_submap_uploads_only_its_own_grid(fleet):
    # the store keeps what it drew: the next render writes the new grid into free room (or
    # the room of the least recently drawn), not the working set again
    submaps, poses = fleet
    ids = sorted(submaps)
    b = MapBuilder(BuilderOptions(use_gpu=False))
    b.render({k: submaps[k] for k in ids[:-1]}, poses)
    store = b._store  # noqa: SLF001
    written, rebuilds = store.bytes_written, store.rebuilds
    b.render(submaps, poses)
    assert store.rebuilds == rebuilds
    new = store.slots[ids[-1]]
    assert store.bytes_written - written == sum(
        n * u for n, u in zip(new.size, store.sink.unit_bytes, strict=True))


def test_free_ranges_take_first_fit_and_merge():
    from agent.mapbuilder.builder.ranges import FreeRanges

    f = FreeRanges(100)
    a, b, c = f.take(30), f.take(30), f.take(30)
    assert (a, b, c, f.take(20)) == (0, 30, 60, None)
    f.give(b, 30)
    assert f.take(40) is None and f.take(10) == 30
    f.give(30, 10)
    f.give(a, 30)
    f.give(c, 30)  # all merged back with the tail
    assert (f.starts, f.lengths) == ([0], [100])
    trial = f.copy()  # taken from without touching the original
    assert trial.take(100) == 0 and trial.take(1) is None
    assert (f.starts, f.lengths) == ([0], [100])


def test_a_held_map_never_changes_and_a_dropped_one_is_redrawn_in_place(fleet):
    submaps, poses = fleet
    b = MapBuilder(BuilderOptions(use_gpu=False))
    held = b.render(submaps, poses)
    before = held.r.copy()
    with pytest.raises(ValueError):
        held.r[0, 0] = 1  # handed out read-only: the frame's own raster
    moved = {k: p + np.array([0.3, 0.0, 0.0]) for k, p in poses.items()}
    b.render(submaps, moved)
    np.testing.assert_array_equal(held.r, before)  # held: the render drew into a copy
    frame_r = b._frame.r  # noqa: SLF001
    del held
    raster_id = id(frame_r)
    del frame_r
    b.render(submaps, poses)  # nothing holds the last map: redrawn in place, no copy
    assert id(b._frame.r) == raster_id  # noqa: SLF001


def test_a_batch_that_replaces_most_of_the_store_keeps_the_grids_it_shares(fleet):
    # a batch naming mostly new grids evicts what it does not name at once and writes only
    # its new grids into the room that frees; the grids it shares stay where they are
    from agent.mapbuilder.builder.packing import HostSink, PackedSubmaps

    submaps, _ = fleet
    subs = [submaps[k] for k in sorted(submaps)]
    store = PackedSubmaps(HostSink(), 64 * 2**20)
    store.sync(subs[:30])
    shared = {sm.id: store.slots[sm.id].offset for sm in subs[15:30]}
    written, rebuilds, cap = store.bytes_written, store.rebuilds, store.cap
    stale = subs[30:45]
    asked = {sm.id for sm in subs[15:45]}
    assert store._replace(stale, [store._pack(sm) for sm in stale], asked)  # noqa: SLF001
    assert (store.rebuilds, store.cap) == (rebuilds, cap)
    assert set(store.slots) == asked
    assert {k: store.slots[k].offset for k in shared} == shared
    assert store.bytes_written - written == sum(
        n * u for sm in stale
        for n, u in zip(store.slots[sm.id].size, store.sink.unit_bytes, strict=True))
    # the new grids took the evicted room: no two resident grids overlap in any pool
    for pool in range(len(cap)):
        spans = sorted((s.at[pool], s.at[pool] + s.size[pool]) for s in store.slots.values()
                       if s.size[pool])
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))
        assert spans[-1][1] <= cap[pool]
    # a batch that needs the pools to grow is refused untouched (the caller rebuilds)
    more = subs[45:] + subs[:15]
    packed = [store._pack(sm) for sm in more]  # noqa: SLF001
    whole = [*subs[15:45], *more]
    assert store._caps(store._need(whole, [store._pack(sm) for sm in whole])) != cap  # noqa: SLF001
    slots = dict(store.slots)
    assert not store._replace(more, packed, {sm.id for sm in subs})  # noqa: SLF001
    assert store.slots == slots
    # and through sync: the same batch again uploads nothing
    written = store.bytes_written
    store.sync(subs[15:45])
    assert store.bytes_written == written
