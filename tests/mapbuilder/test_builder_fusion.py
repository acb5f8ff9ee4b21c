"""Builder fusion: the depth-cost rules, and the WGSL shader held equal to the NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from protocol.submap import Submap, SubmapId
from tests.support.synthetic_maps import make_submaps, make_world


@pytest.fixture(scope="module")
def scene():
    """Trinary front-end-like submaps, plus graded copies of three of them (likelihoods
    between the extremes, so the certainty term and the bounds' floors take part)."""
    world = make_world(40, 30, seed=3)
    submaps, poses = make_submaps(world, 10, robots=3, seed=3)
    rng = np.random.default_rng(3)
    for k in sorted(submaps)[:3]:
        sm = submaps[k]
        occ = sm.occupancy
        graded = np.where(occ == 0, rng.integers(5, 60, occ.shape),
                          np.where(occ == 255, rng.integers(170, 250, occ.shape), 128))
        gid = SubmapId("g" + k.robot, k.seq)
        submaps[gid] = Submap(id=gid, resolution=sm.resolution, origin=sm.origin,
                              occupancy=graded.astype(np.uint8), vertical=sm.vertical,
                              stamp=sm.stamp + 1.0)
        poses[gid] = poses[k] + np.array([0.35, -0.2, 0.05])
    return world, submaps, poses


def _square(robot: str, seq: int, value: int, size: int = 40, stamp: float = 0.0,
            origin: tuple[float, float] = (-2.0, -2.0), res: float = 0.1) -> Submap:
    occ = np.full((size, size), value, dtype=np.uint8)
    vert = np.full((size, size), seq, dtype=np.uint8)
    return Submap(id=SubmapId(robot, seq), resolution=res, origin=origin, occupancy=occ,
                  vertical=vert, stamp=stamp)


def _at(gmap, x: float, y: float, channel: str = "r") -> int:
    col = int((x - gmap.origin[0]) / gmap.resolution)
    row = int((y - gmap.origin[1]) / gmap.resolution)
    return int(gmap.channel(channel)[row, col])


def test_unknown_never_hides_known():
    known = _square("a", 1, 250, stamp=0.0)
    unknown = _square("b", 2, 128, stamp=100.0)  # newer, same place, all unknown
    m = MapBuilder(use_gpu=False).render({known.id: known, unknown.id: unknown},
                                         {known.id: np.zeros(3), unknown.id: np.zeros(3)})
    assert _at(m, 0.05, 0.05) == 250
    assert _at(m, 0.05, 0.05, "b") == 1


def test_nearer_origin_wins_and_certainty_beats_distance():
    a = _square("a", 1, 250, size=80, origin=(-4.0, -4.0))
    b = _square("b", 2, 6, size=80, origin=(-4.0, -4.0))  # as certain as a
    poses = {a.id: np.array([0.0, 0.0, 0.0]), b.id: np.array([3.0, 0.0, 0.0])}
    m = MapBuilder(use_gpu=False).render({a.id: a, b.id: b}, poses)
    assert _at(m, 0.5, 0.0) == 250  # nearer a's origin
    assert _at(m, 2.5, 0.0) == 6  # nearer b's origin
    # a barely known cell loses to a certain one even near its own origin
    c = _square("c", 3, 140, size=80, origin=(-4.0, -4.0))
    poses[c.id] = np.array([0.4, 0.0, 0.0])
    m = MapBuilder(use_gpu=False).render({a.id: a, b.id: b, c.id: c}, poses)
    assert _at(m, 0.45, 0.05) == 250


def test_newer_submap_wins_at_equal_distance():
    old = _square("a", 1, 230, stamp=10.0)
    new = _square("b", 2, 26, stamp=500.0)  # as certain as the old one
    poses = {old.id: np.zeros(3), new.id: np.zeros(3)}
    m = MapBuilder(use_gpu=False).render({old.id: old, new.id: new}, poses)
    assert _at(m, 0.55, 0.35) == 26


def test_ties_go_to_the_first_submap_id_whatever_the_input_order():
    a = _square("a", 1, 230)
    b = _square("b", 2, 30)
    poses = {a.id: np.zeros(3), b.id: np.zeros(3)}
    m1 = MapBuilder(use_gpu=False).render({a.id: a, b.id: b}, poses)
    m2 = MapBuilder(use_gpu=False).render({b.id: b, a.id: a}, dict(reversed(poses.items())))
    assert _at(m1, 0.3, 0.3) == 230
    np.testing.assert_array_equal(m1.r, m2.r)


def test_map_matches_the_world(scene):
    world, submaps, poses = scene
    submaps = {k: v for k, v in submaps.items() if not k.robot.startswith("g")}  # true poses
    m = MapBuilder(use_gpu=False).render(submaps, poses)
    assert m.origin[0] <= 0 and m.origin[1] <= 0
    occ_rows, occ_cols = np.nonzero(m.r > 160)
    wx = m.origin[0] + (occ_cols + 0.5) * m.resolution
    wy = m.origin[1] + (occ_rows + 0.5) * m.resolution
    wc, wr = (wx / 0.1).astype(int), (wy / 0.1).astype(int)
    ok = (wc >= 0) & (wr >= 0) & (wc < world.occupied.shape[1]) & (wr < world.occupied.shape[0])
    assert ok.all()
    near = np.zeros_like(world.occupied)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= np.roll(np.roll(world.occupied, dr, 0), dc, 1)
    assert near[wr, wc].mean() > 0.99  # occupied map cells are walls of the world
    assert (m.r == 0).sum() > 10 * (m.r > 160).sum()
    assert m.g.max() > 60 and m.g[m.r < 96].mean() < m.g[m.r > 160].mean()


def test_empty_input_renders_unknown():
    m = MapBuilder(use_gpu=False).render({}, {})
    assert np.all(m.r == 128) and m.submaps == 0


def test_bad_input_is_named():
    a = _square("a", 1, 230)
    with pytest.raises(ValueError, match="a/1"):
        MapBuilder(use_gpu=False).render({a.id: a}, {a.id: np.array([np.nan, 0, 0])})
    with pytest.raises(ValueError, match="a/1 must be"):
        MapBuilder(use_gpu=False).render({a.id: a}, {a.id: np.zeros(2)})
    with pytest.raises(ValueError, match="holds submap"):
        MapBuilder(use_gpu=False).render({SubmapId("z", 9): a}, {SubmapId("z", 9): np.zeros(3)})
    with pytest.raises(ValueError, match="blur_sigma_m"):
        BuilderOptions(blur_sigma_m=5.0)


@pytest.mark.gpu
def test_shader_equals_reference(gpu, scene):
    _, submaps, poses = scene
    # rotate some, add a coarser submap and exact duplicates (ties) to exercise every path
    poses = dict(poses)
    extra = _square("z", 0, 250, size=50, origin=(-2.5, -2.5), res=0.2, stamp=1e4)
    dup = _square("z", 1, 250, size=50, origin=(-2.5, -2.5), res=0.2, stamp=1e4)
    # and a grid of an odd number of cells with B all 0 (stored R only, two cells a unit)
    odd = _square("y", 0, 230, size=51, origin=(-2.5, -2.5), stamp=5e3)
    submaps = dict(submaps) | {extra.id: extra, dup.id: dup, odd.id: odd}
    poses[extra.id] = poses[dup.id] = np.array([10.0, 10.0, 0.7])
    poses[odd.id] = np.array([2.0, 9.0, 1.1])
    ref = MapBuilder(use_gpu=False).render(submaps, poses)
    builder = MapBuilder(use_gpu=True)
    shd = builder.render(submaps, poses)
    # the grids lie in the cell texture row after row: some of them wrap onto the next row;
    # R-only grids (offset's bit 0) and R | B ones both take part
    from agent.mapbuilder.builder.gpu import CELLS_PER_TEXEL

    width = builder._kernels.sink.width * CELLS_PER_TEXEL  # noqa: SLF001
    offset = np.array([builder._store.slots[k].offset for k in sorted(submaps)])  # noqa: SLF001
    r_only = (offset & 1) == 1
    assert r_only.any() and not r_only.all()
    assert all(r_only[i] == (not submaps[k].vertical.any()) for i, k in enumerate(sorted(submaps)))
    cells = np.array([submaps[k].occupancy.size for k in sorted(submaps)])
    first = offset & ~3
    end = first + np.where(r_only, -(-cells // 2), cells) - 1
    assert np.any(first // width != end // width)
    for c in "rgb":
        np.testing.assert_array_equal(ref.channel(c), shd.channel(c), err_msg=c)
    assert (ref.r != 128).mean() > 0.1


@pytest.mark.gpu
def test_shader_store_grows_and_compacts(gpu, scene):
    # a builder that first saw few submaps must reallocate its cell texture (compacting the
    # store) and its per-render tables when more arrive, and stay equal to the reference
    _, submaps, poses = scene
    ids = sorted(submaps)
    builder = MapBuilder(use_gpu=True)
    few = {k: submaps[k] for k in ids[:2]}
    builder.render(few, poses)
    texture = builder._kernels.sink.texture  # noqa: SLF001
    shd = builder.render(submaps, poses)
    assert builder._kernels.sink.texture is not texture  # noqa: SLF001
    ref = MapBuilder(use_gpu=False).render(submaps, poses)
    for c in "rgb":
        np.testing.assert_array_equal(ref.channel(c), shd.channel(c), err_msg=c)
    again = builder.render(few, poses)  # and back: fewer submaps in the same store
    ref = MapBuilder(use_gpu=False).render(few, poses)
    np.testing.assert_array_equal(ref.r, again.r)


def test_early_stop_loses_nothing(scene):
    from agent.mapbuilder.builder import reference
    from agent.mapbuilder.builder.depth_cost import certainty_weight
    from agent.mapbuilder.builder.packing import (
        HostSink,
        PackedSubmaps,
        known_block_tables,
        min_uncertainties,
    )
    from agent.mapbuilder.builder.tiles import submap_table, tile_lists
    from agent.mapbuilder.builder.window import choose_region

    _, submaps, poses = scene
    opts = BuilderOptions()
    ids = sorted(submaps)
    subs = [submaps[k] for k in ids]
    pose_arr = np.array([poses[k] for k in ids])
    region, _ = choose_region(subs, pose_arr, None, opts)
    table = submap_table(subs, pose_arr, region, opts)
    sink = HostSink()
    store = PackedSubmaps(sink, 2**28)
    offsets = store.sync(subs)
    wc = certainty_weight(opts)
    table.floor = min_uncertainties(store, subs) * wc  # the bounds the builder uses
    assert table.floor.max() > 0
    lists = tile_lists(table, region, known=known_block_tables(store, subs))
    fast = reference.fuse(lists, table, sink, offsets, wc)
    full = reference.fuse(lists, table, sink, offsets, wc, exhaustive=True)
    np.testing.assert_array_equal(fast[0], full[0])
    np.testing.assert_array_equal(fast[1], full[1])
    assert (full[0] != 128).mean() > 0.1


def _occupancy_raster(n: int, seed: int) -> np.ndarray:
    """A padded R raster of 3 x 2 tiles, with occupied cells up to its edges."""
    rng = np.random.default_rng(seed)
    r = rng.choice(np.array([0, 128, 200, 255], dtype=np.uint8), size=(64, 96),
                   p=[0.5, 0.3, 0.05, 0.15])
    return np.pad(r, n, constant_values=0)


@pytest.mark.parametrize("sigma", [0.0, 0.1, 0.2, 0.24])
def test_whole_window_blur_equals_tile_blur(sigma):
    from agent.mapbuilder.builder import reference

    n = BuilderOptions(blur_sigma_m=sigma).blur_taps_half
    r_pad = _occupancy_raster(n, seed=int(sigma * 100))
    txy = np.array([[x, y] for y in range(2) for x in range(3)])
    tiles = reference.blur_tiles(r_pad, n, txy)
    whole = reference.blur_window(r_pad, n)
    assert whole.shape == (64, 96)
    as_tiles = whole.reshape(2, 32, 3, 32).transpose(0, 2, 1, 3).reshape(6, 32, 32)
    np.testing.assert_array_equal(as_tiles, tiles)
    assert tiles.max() > 0


@pytest.mark.gpu
def test_blur_shader_equals_reference(gpu):
    # on a CPU adapter the builder blurs on the host; the shader (for real GPUs) must agree
    from agent.mapbuilder.builder import reference
    from agent.mapbuilder.builder.gpu import GpuKernels

    kernels = GpuKernels(gpu)
    for n in (1, 8):
        r_pad = _occupancy_raster(n, seed=n)
        txy = np.array([[x, y] for y in range(2) for x in range(3)])
        np.testing.assert_array_equal(kernels.blur(r_pad, n, txy),
                                      reference.blur_tiles(r_pad, n, txy))
