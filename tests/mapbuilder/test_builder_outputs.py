"""Map files: PNG (zlib only), ROS map_server PGM + YAML read back as map_server does, NPZ."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.builder import MapBuilder
from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.outputs import (
    GRAPH_BLUE,
    decode_png,
    encode_png,
    read_map_server,
    read_npz,
    region_png,
    write_map_server,
    write_npz,
    write_png,
)
from tests.support.synthetic_maps import make_submaps, make_world


@pytest.fixture(scope="module")
def rendered() -> tuple[GlobalMap, dict]:
    world = make_world(30, 30, seed=7)
    submaps, poses = make_submaps(world, 6, robots=1, seed=7)
    m = MapBuilder(use_gpu=False, datum=(500000.0, 6500000.0)).render(submaps, poses)
    return m, poses


@pytest.fixture(scope="module")
def gmap(rendered) -> GlobalMap:
    return rendered[0]


def test_png_roundtrip_and_colours(tmp_path, gmap):
    path = write_png(gmap, tmp_path / "map.png")
    img = decode_png(path.read_bytes())
    assert img.shape == gmap.shape
    flipped = img[::-1]
    assert np.all(flipped[gmap.r == 0] == 255)  # free is white
    assert np.all(flipped[gmap.r == 255] == 0)  # occupied is black
    assert np.all(flipped[gmap.r == 128] == 127)
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(decode_png(encode_png(rgb)), rgb)
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2), np.float32))


def test_png_overlays(tmp_path, rendered):
    gmap, pose_dict = rendered
    poses = list(pose_dict.values())
    edges = list(zip(poses[:-1], poses[1:], strict=True))
    traj = {"r0": np.array([p[:2] for p in poses])}
    img = decode_png(write_png(gmap, tmp_path / "g.png", graph_edges=edges).read_bytes())
    assert img.ndim == 3 and (img == GRAPH_BLUE).all(axis=2).sum() > 50
    # the first pose's pixel is on the graph
    row = gmap.shape[0] - 1 - int((poses[1][1] - gmap.origin[1]) / gmap.resolution)
    col = int((poses[1][0] - gmap.origin[0]) / gmap.resolution)
    assert tuple(img[row, col]) == GRAPH_BLUE
    img2 = decode_png(write_png(gmap, tmp_path / "t.png", trajectories=traj).read_bytes())
    assert (img2[:, :, 0] != img2[:, :, 2]).sum() > 50


def test_map_server_pair_reads_back_as_map_server_would(tmp_path, gmap):
    pgm, yaml = write_map_server(gmap, tmp_path / "fleet")
    assert pgm.name == "fleet.pgm" and yaml.name == "fleet.yaml"
    data, meta = read_map_server(yaml)
    np.testing.assert_array_equal(data, gmap.trinary())
    assert meta["resolution"] == gmap.resolution
    assert meta["origin"] == [gmap.origin[0], gmap.origin[1], 0.0]
    assert meta["negate"] == 0 and meta["mode"] == "trinary"
    assert {0, 100, -1} == set(np.unique(data).tolist())
    text = pgm.read_bytes()
    assert text.startswith(b"P5\n")
    (tmp_path / "bad.yaml").write_text("image fleet.pgm\n")
    with pytest.raises(ValueError, match="bad.yaml:1"):
        read_map_server(tmp_path / "bad.yaml")


def test_npz_keeps_the_georeference(tmp_path, gmap):
    back = read_npz(write_npz(gmap, tmp_path / "m.npz"))
    for c in "rgb":
        np.testing.assert_array_equal(back.channel(c), gmap.channel(c))
    assert back.origin == gmap.origin and back.resolution == gmap.resolution
    assert back.datum == (500000.0, 6500000.0)


def test_extract_region_and_resolution(gmap):
    x0, y0, x1, y1 = gmap.bounds()
    arr, origin, res = gmap.extract((x0 + 0.8, y0 + 0.8, x0 + 4.8, y0 + 2.8), "r", 0.4)
    assert res == pytest.approx(0.4) and arr.shape == (5, 10)
    assert origin == pytest.approx((x0 + 0.8, y0 + 0.8))
    fine, _, _ = gmap.extract((x0 + 0.8, y0 + 0.8, x0 + 4.8, y0 + 2.8), "r")
    blocks = fine.reshape(5, 4, 10, 4)
    np.testing.assert_array_equal(arr > 160, (blocks > 160).any(axis=(1, 3)))
    g, _, _ = gmap.extract(None, "g", 0.2)
    assert g.shape == (gmap.shape[0] // 2, gmap.shape[1] // 2)
    with pytest.raises(ValueError, match="whole multiple"):
        gmap.extract(None, "r", 0.15)
    with pytest.raises(ValueError, match="unknown channel"):
        gmap.extract(None, "q")


def test_region_png_is_north_up(gmap):
    x0, y0, x1, y1 = gmap.bounds()
    img = decode_png(region_png(gmap, (x0, y0, x1, y1), "r", 0.2))
    arr, _, _ = gmap.extract((x0, y0, x1, y1), "r", 0.2)
    np.testing.assert_array_equal(img, (255 - arr)[::-1])
    g = decode_png(region_png(gmap, None, "g"))
    np.testing.assert_array_equal(g, gmap.g[::-1])
