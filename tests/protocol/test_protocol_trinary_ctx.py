"""The ``trinary-ctx`` occupancy packing: exact on real front-end grids, smaller than
``trinary2`` there, deltas of it rebuild bit for bit, and bad frames are refused with a reason."""

from __future__ import annotations

import numpy as np
import pytest
import zstandard

from agent.sim import FleetSimulator, load_scenario
from agent.slam import LocalSlam, LocalSlamOptions, SubmapClosed, SubmapUpdated
from protocol import trinary_ctx
from protocol.channels import GridError, compress_bytes
from protocol.envelope import decode, encode, encode_delta, rebuild_full
from protocol.errors import DecodeError
from protocol.grid_delta import DeltaError, dictionaries, make_delta, resolve
from protocol.messages import SubmapGrid


@pytest.fixture(scope="module")
def frontend_revisions():
    """What robot r1's front-end makes of 40 s of the small scenario (several revisions)."""
    sc = load_scenario("small", seed=0)
    slam = LocalSlam("r1", LocalSlamOptions(), datum=sc.datum)
    out = []
    for rd in FleetSimulator(sc, seed=0).readings("r1", 40.0):
        out += [ev.submap for ev in slam.add(rd) if isinstance(ev, SubmapUpdated | SubmapClosed)]
    out += [ev.submap for ev in slam.finish() if isinstance(ev, SubmapUpdated | SubmapClosed)]
    assert len(out) >= 3
    return out


def test_real_grids_round_trip_exactly_and_shrink(frontend_revisions):
    ctx_total = t2_total = 0
    for sm in frontend_revisions:
        grid = SubmapGrid.from_submap(sm, level=15, ctx=True)
        assert grid.packing == "trinary-ctx"
        back = decode(encode(grid, "r1", 1, 0.0)).body
        np.testing.assert_array_equal(back.occupancy_array(), sm.occupancy)
        np.testing.assert_array_equal(back.vertical_array(), sm.vertical)
        ctx_total += len(grid.occupancy)
        t2_total += len(SubmapGrid.from_submap(sm, level=15, ctx=False).occupancy)
    assert ctx_total < t2_total


def test_the_default_writes_trinary2(frontend_revisions):
    assert SubmapGrid.from_submap(frontend_revisions[0]).packing == "trinary2"


def test_a_delta_of_a_ctx_grid_rebuilds_the_stored_envelope(frontend_revisions):
    pairs = zip(frontend_revisions[:-1], frontend_revisions[1:], strict=True)
    base, new = next((a, b) for a, b in pairs if a.id == b.id and a.revision < b.revision)
    full = SubmapGrid.from_submap(new, level=15, ctx=True)
    assert full.packing == "trinary-ctx"
    stored = encode(full, "r1", 7, 3.0)
    delta = make_delta(full, base, 15)
    assert delta is not None and delta.packing == "trinary-ctx"
    key = f"magicmap/f/robots/r1/submaps/{new.id.seq}/grid"
    env = decode(encode_delta(stored, delta), key_expr=key)
    assert rebuild_full(env, resolve(env.body, base)) == stored
    n = new.shape[0] * new.shape[1]
    bad = delta.model_copy(update={"occupancy": compress_bytes(b"\xff" * ((n + 3) // 4), 15,
                                                               dictionaries(base, delta)[0])})
    with pytest.raises(DeltaError, match="code 3") as err:
        resolve(bad, base)
    assert err.value.reason == "grid"


def test_odd_shapes_round_trip():
    rng = np.random.default_rng(3)
    for h, w in [(1, 1), (1, 7), (9, 1), (5, 3), (33, 70)]:
        occ = rng.choice(np.array([0, 128, 255], np.uint8), size=(h, w))
        np.testing.assert_array_equal(trinary_ctx.decode(trinary_ctx.encode(occ, 3), h, w), occ)
    assert trinary_ctx.encode(np.array([[0, 7]], np.uint8), 3) is None


def _grid_with(frame: bytes, h: int, w: int) -> SubmapGrid:
    vert = compress_bytes(bytes(h * w), 3)
    return SubmapGrid(robot="r1", seq=1, revision=0, stamp=1.0, width=w, height=h,
                      resolution=0.1, origin=(0.0, 0.0), vertical=vert, occupancy=frame,
                      packing="trinary-ctx")


def test_bad_frames_are_refused_with_a_reason():
    h, w = 6, 10
    occ = np.full((h, w), 128, np.uint8)
    occ[2:4, 1:8] = 0
    good = trinary_ctx.encode(occ, 3)
    raw = zstandard.ZstdDecompressor().decompress(good)
    counts = np.frombuffer(raw[: 4 * 81], "<u4").copy()
    bad_counts = counts.copy()
    bad_counts[np.argmax(counts)] += 1
    with pytest.raises(ValueError, match="add up to 61"):
        _grid_with(compress_bytes(bad_counts.tobytes() + raw[4 * 81:], 3), h, w)
    moved = counts.copy()  # right total, wrong split: some context is overdrawn
    k = int(np.argmax(counts))
    moved[k] -= 1
    moved[(k + 1) % 81] += 1
    with pytest.raises(ValueError, match="fewer cells"):
        _grid_with(compress_bytes(moved.tobytes() + raw[4 * 81:], 3), h, w)
    with pytest.raises(ValueError, match="code 3"):
        _grid_with(compress_bytes(raw[: 4 * 81] + b"\xff" * (len(raw) - 4 * 81), 3), h, w)
    with pytest.raises(ValueError, match="grid needs"):  # a trinary2-sized frame
        _grid_with(compress_bytes(raw[4 * 81:], 3), h, w)
    with pytest.raises(GridError):
        trinary_ctx.decode(good[:-3], h, w)
    data = encode(_grid_with(good, h, w), "r1", 1, 0.0)
    np.testing.assert_array_equal(decode(data).body.occupancy_array(), occ)
    for cut in (len(data) // 2, len(data) - 1):
        with pytest.raises(DecodeError):
            decode(data[:cut])
    flipped = bytearray(data)
    flipped[data.find(good) + len(good) // 2] ^= 0x10
    with pytest.raises(DecodeError) as err:
        decode(bytes(flipped))
    assert err.value.reason == "grid"
