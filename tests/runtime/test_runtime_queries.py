"""Map and graph query replies: region, channel, resolution and format parameters."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import zstandard

from agent.demo.report import decode_raw_map
from agent.mapbuilder.builder import GlobalMap
from agent.mapbuilder.builder.outputs import decode_png
from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from agent.runtime.queries import crop, graph_snapshot, map_reply
from protocol.submap import SubmapId


def gmap() -> GlobalMap:
    r = np.arange(40 * 60, dtype=np.uint32).reshape(40, 60).astype(np.uint8)
    return GlobalMap(r=r, g=r // 2, b=r // 3, origin=(-2.0, 1.0), resolution=0.1)


def test_region_channel_and_resolution() -> None:
    m = gmap()
    data, origin, res = crop(m, {"region": "-1,1.5,1,2.5", "channel": "g"})
    assert data.shape == (10, 20) and origin == pytest.approx((-1.0, 1.5)) and res == 0.1
    np.testing.assert_array_equal(data, m.g[5:15, 10:30])
    data, _, res = crop(m, {"resolution": "0.2", "channel": "r"})
    assert data.shape == (20, 30) and res == pytest.approx(0.2)
    with pytest.raises(ValueError, match="region must be"):
        crop(m, {"region": "1,2"})
    with pytest.raises(ValueError, match="channel must be"):
        crop(m, {"channel": "x"})


def test_png_is_north_up_and_raw_round_trips() -> None:
    m = gmap()
    img = decode_png(map_reply(m, {"channel": "r"}))
    np.testing.assert_array_equal(img, m.r[::-1])
    back = decode_raw_map(map_reply(m, {"format": "raw"}))
    np.testing.assert_array_equal(back.b, m.b)
    assert back.origin == m.origin and back.resolution == m.resolution
    raw = msgpack.unpackb(map_reply(m, {"format": "raw", "channel": "r"}))
    cells = np.frombuffer(zstandard.ZstdDecompressor().decompress(raw["data"]), np.uint8)
    np.testing.assert_array_equal(cells.reshape(raw["shape"]), m.r)


def test_a_raw_map_reply_is_bounded_before_it_is_decompressed() -> None:
    bomb = zstandard.ZstdCompressor(level=3).compress(bytes(256 * 1024 * 1024))
    assert len(bomb) < 64 * 1024  # an 8 kB-class reply that would inflate to 256 MiB
    for shape, blob, why in [([10, 10], bomb, "declares"), ([1 << 16, 1 << 16], bomb, "shape"),
                             ([10, 10, 4], bomb, "shape"), ([0, 5], b"", "shape"),
                             ([4, 4], b"not zstd", "corrupt")]:
        raw = msgpack.packb({"shape": shape, "origin": [0, 0], "resolution": 0.1,
                             "data": blob}, use_bin_type=True)
        with pytest.raises(ValueError, match=why):
            decode_raw_map(raw)
    with pytest.raises(ValueError, match="malformed"):
        decode_raw_map(b"\xc1")


def test_graph_snapshot_lists_nodes_edges_and_counts() -> None:
    g = FleetGraph()
    a, b = SubmapId("r1", 0), SubmapId("r1", 1)
    g.add_prior(Prior("gps:r1:0", "gps", a, np.zeros(3), np.eye(3)))
    g.add_relative(Relative("odometry:r1:0:r1:1", "odometry", a, b, np.array([4.0, 0, 0]),
                            100 * np.eye(3)))
    g.apply_lockdown(a, np.zeros(3), 0)
    snap = graph_snapshot(g, "r2", 12.0, master=False)
    assert {(n["robot"], n["seq"]) for n in snap["nodes"]} == {("r1", 0), ("r1", 1)}
    assert snap["edges"] == [{"id": "odometry:r1:0:r1:1", "kind": "odometry",
                              "frm": ["r1", 0], "to": ["r1", 1]}]
    assert snap["constraint_kinds"] == {"odometry": 1, "gps": 1} and snap["lockdowns"] == 1
    assert [n["fixed"] for n in sorted(snap["nodes"], key=lambda n: n["seq"])] == [True, False]
