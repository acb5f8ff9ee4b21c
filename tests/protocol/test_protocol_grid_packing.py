"""The trinary 2-bit occupancy packing: exact round trips, raw fallback, old grids still read."""

from __future__ import annotations

import numpy as np
import pytest
import zstandard

from protocol.channels import compress_channel, pack_trinary, unpack_trinary
from protocol.envelope import decode, encode
from protocol.errors import DecodeError
from protocol.messages import SubmapGrid
from protocol.submap import Submap, SubmapId


def trinary_submap(h: int, w: int, seed: int = 0) -> Submap:
    rng = np.random.default_rng(seed)
    occ = rng.choice(np.array([0, 128, 255], np.uint8), size=(h, w), p=[0.3, 0.65, 0.05])
    vert = rng.integers(0, 256, size=(h, w), dtype=np.uint8)
    return Submap(id=SubmapId("r1", 3), occupancy=occ, vertical=vert, origin=(1.0, -2.0),
                  resolution=0.1, stamp=5.0, revision=2, closed=True)


@pytest.mark.parametrize("shape", [(1, 1), (3, 5), (70, 131)])  # cell counts not a multiple of 4
def test_trinary_grid_round_trips_exactly_and_is_packed(shape):
    sm = trinary_submap(*shape)
    grid = SubmapGrid.from_submap(sm)
    assert grid.packing == "trinary2"
    back = decode(encode(grid, "r1", 1, 0.0)).body
    np.testing.assert_array_equal(back.occupancy_array(), sm.occupancy)
    np.testing.assert_array_equal(back.vertical_array(), sm.vertical)


def test_pack_false_writes_what_older_builds_wrote():
    sm = trinary_submap(20, 30)
    raw = SubmapGrid.from_submap(sm, pack=False)
    assert raw.packing == "raw"
    np.testing.assert_array_equal(raw.occupancy_array(), sm.occupancy)


def test_a_non_trinary_channel_is_sent_raw_and_exact():
    sm = trinary_submap(10, 10)
    occ = sm.occupancy.copy()
    occ[4, 4] = 200  # a probability, not a trinary value
    sm2 = Submap(id=sm.id, occupancy=occ, vertical=sm.vertical, origin=sm.origin,
                 resolution=sm.resolution, stamp=sm.stamp)
    assert pack_trinary(occ) is None
    grid = SubmapGrid.from_submap(sm2)
    assert grid.packing == "raw"
    np.testing.assert_array_equal(grid.occupancy_array(), occ)


def test_a_grid_without_the_packing_field_still_decodes():
    """What older builds wrote (and stores still hold): no ``packing``, raw occupancy."""
    sm = trinary_submap(6, 7)
    fields = SubmapGrid.from_submap(sm, pack=False).model_dump()
    del fields["packing"]
    grid = SubmapGrid(**fields)
    np.testing.assert_array_equal(grid.occupancy_array(), sm.occupancy)


def test_a_bad_packed_channel_is_refused_with_a_reason():
    w, h = 8, 4
    base = dict(robot="r1", seq=1, revision=0, stamp=1.0, width=w, height=h, resolution=0.1,
                origin=(0.0, 0.0), vertical=compress_channel(np.zeros((h, w), np.uint8)),
                packing="trinary2")
    cctx = zstandard.ZstdCompressor(write_content_size=True)
    with pytest.raises(ValueError, match="code 3"):
        SubmapGrid(**base, occupancy=cctx.compress(b"\xff" * 8))
    with pytest.raises(ValueError, match="grid needs 8"):  # a raw-sized frame called packed
        SubmapGrid(**base, occupancy=compress_channel(np.zeros((h, w), np.uint8)))
    good = SubmapGrid(**base, occupancy=cctx.compress(b"\x55" * 8))
    data = encode(good, "r1", 1, 0.0)
    assert decode(data).body.occupancy_array().tolist() == [[128] * w] * h
    bad = data.replace(b"trinary2", b"trinary9")
    with pytest.raises(DecodeError):
        decode(bad)


def test_unpack_is_the_inverse_of_pack():
    occ = np.array([0, 128, 255, 255, 0], np.uint8)
    packed = np.frombuffer(pack_trinary(occ), np.uint8)
    assert len(packed) == 2
    np.testing.assert_array_equal(unpack_trinary(packed, 5, "t"), occ)
