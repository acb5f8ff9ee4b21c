"""The console's tile diffing: world-aligned tiles, only changed ones encoded, removed ones
reported, cells exactly the map's."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.outputs import decode_png
from agent.web.tiles import TileDiffer, TileOptions, tile_cells
from protocol.submap import UNKNOWN


def gmap(shape=(300, 520), origin=(-12.8, 0.0), seed=0) -> GlobalMap:
    rng = np.random.default_rng(seed)
    r = rng.integers(0, 256, shape, dtype=np.uint8)
    g = rng.integers(0, 256, shape, dtype=np.uint8)
    b = rng.integers(0, 256, shape, dtype=np.uint8)
    return GlobalMap(r=r, g=g, b=b, origin=origin, resolution=0.1)


def test_first_cut_sends_every_tile_then_only_changes() -> None:
    m = gmap()
    d = TileDiffer(TileOptions(size=128))
    first = d.diff(m)
    # origin -128 cells: columns -128..391 -> tiles -1..3; rows 0..299 -> tiles 0..2
    assert sorted((t.x, t.y) for t in first.changed) == [(x, y) for x in range(-1, 4)
                                                         for y in range(3)]
    assert d.diff(m).changed == []  # nothing changed: nothing sent
    m.r[140, 300] ^= 0xFF           # one cell: row 140 -> tile y 1; col 300 - 128 = 172 -> x 1
    again = d.diff(m)
    assert [(t.x, t.y) for t in again.changed] == [(1, 1)] and again.removed == []


def test_tiles_keep_their_identity_when_the_map_grows() -> None:
    m = gmap()
    d = TileDiffer(TileOptions(size=128))
    d.diff(m)
    grown = GlobalMap(r=np.full((300, 520 + 256), UNKNOWN, np.uint8),
                      g=np.zeros((300, 776), np.uint8), b=np.zeros((300, 776), np.uint8),
                      origin=(-12.8 - 25.6, 0.0), resolution=0.1)
    for ch in ("r", "g", "b"):
        getattr(grown, ch)[:, 256:] = getattr(m, ch)
    diff = d.diff(grown)
    # the old area's tiles are the same cells in the same tiles: only the new columns' tiles
    assert sorted({t.x for t in diff.changed}) == [-3, -2]
    shrunk = GlobalMap(r=m.r[:, 128:], g=m.g[:, 128:], b=m.b[:, 128:],
                       origin=(0.0, 0.0), resolution=0.1)
    diff = d.diff(shrunk)
    assert sorted(diff.removed) == [(x, y) for x in (-3, -2, -1) for y in range(3)]


def test_tile_cells_are_the_maps_cells_north_up_in_the_png() -> None:
    m = gmap(shape=(100, 70), origin=(0.5, -0.3))  # not on a tile edge
    d = TileDiffer(TileOptions(size=64))
    diff = d.diff(m)
    by = {(t.x, t.y): decode_png(t.png) for t in diff.changed}
    # cell index of [0, 0] = (5, -3): tiles x 0..1, y -1..1
    assert sorted(by) == [(x, y) for x in (0, 1) for y in (-1, 0, 1)]
    img = by[(0, 0)][::-1]  # back to rows growing with y
    np.testing.assert_array_equal(img[0:61, 5:64, 0], m.r[3:64, 0:59])
    np.testing.assert_array_equal(img[0:61, 5:64, 2], m.b[3:64, 0:59])
    assert np.all(img[:, :5, 0] == UNKNOWN) and np.all(img[:, :5, 1] == 0)  # outside the map
    cells = tile_cells(m, 0, -1, 64)
    np.testing.assert_array_equal(cells[61:, 5:64, 1], m.g[0:3, 0:59])


def test_too_many_tiles_is_an_error() -> None:
    with pytest.raises(ValueError, match="tiles"):
        TileDiffer(TileOptions(size=16, max_tiles=10)).diff(gmap(shape=(100, 100)))
