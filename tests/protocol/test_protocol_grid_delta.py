"""Delta grids: a revision compressed against an earlier one rebuilds, bit for bit and under the
sender's signature, the full envelope the sender stored; a receiver without that base (or with
another grid under its number) is refused with a reason; old messages still decode."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from protocol import envelope
from protocol.channels import GridError
from protocol.envelope import decode, encode, encode_delta, rebuild_full
from protocol.errors import DecodeError
from protocol.grid_delta import DeltaError, make_delta, recut, resolve
from protocol.messages import RobotPose, SubmapGrid
from protocol.submap import Submap, SubmapId

KEY = b"0123456789abcdef-fleet-key"
LEVEL = 15


def open_and_closed(seed: int = 0, grow: tuple[int, int] = (6, 3), trinary: bool = True
                    ) -> tuple[Submap, Submap]:
    """An open revision and the closed one after it: the grid grew by ``grow`` cells to the
    lower left (so the origin moved) and a strip of new cells was seen."""
    rng = np.random.default_rng(seed)
    h, w = 60, 80
    values = np.array([0, 128, 255], np.uint8)
    occ = rng.choice(values, size=(h, w), p=[0.3, 0.6, 0.1])
    if not trinary:
        occ[5, 5] = 77
    vert = np.zeros((h, w), np.uint8)
    vert[10:20, 10:30] = rng.integers(0, 255, size=(10, 20), dtype=np.uint8)
    base = Submap(id=SubmapId("r1", 7), resolution=0.1, origin=(-4.0, -3.0), occupancy=occ,
                  vertical=vert, stamp=10.0, closed=False, revision=2)
    gy, gx = grow
    occ2 = np.full((h + gy, w + gx), 128, np.uint8)
    occ2[gy:, gx:] = occ
    occ2[: gy + 4, :] = rng.choice(values, size=(gy + 4, w + gx))
    vert2 = np.zeros_like(occ2)
    vert2[gy:, gx:] = vert
    closed = Submap(id=base.id, resolution=0.1, origin=(-4.0 - 0.1 * gx, -3.0 - 0.1 * gy),
                    occupancy=occ2, vertical=vert2, stamp=15.0, closed=True, revision=3)
    return base, closed


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("trinary", [True, False], ids=["trinary2", "raw"])
def test_delta_rebuilds_the_stored_envelope_bit_for_bit(key, trinary):
    base, closed = open_and_closed(trinary=trinary)
    full = SubmapGrid.from_submap(closed, level=LEVEL)
    assert full.packing == ("trinary2" if trinary else "raw")
    stored = encode(full, "r1", 41, 15.5, key=key)
    delta = make_delta(full, base, LEVEL)
    assert delta is not None and delta.is_delta and delta.base.revision == base.revision
    live = encode_delta(stored, delta, key=key)
    assert len(live) < 0.6 * len(stored)  # most cells are the base's

    env = decode(live, key_expr="magicmap/f/robots/r1/submaps/7/grid", key=key)
    assert env.seq == 41 and env.stamp == 15.5 and env.body.is_delta
    rebuilt = rebuild_full(env, resolve(env.body, base))
    assert rebuilt == stored
    back = decode(rebuilt, key=key).body
    np.testing.assert_array_equal(back.occupancy_array(), closed.occupancy)
    np.testing.assert_array_equal(back.vertical_array(), closed.vertical)


def test_a_delta_grid_has_no_cells_until_resolved():
    base, closed = open_and_closed()
    delta = make_delta(SubmapGrid.from_submap(closed, level=LEVEL), base, LEVEL)
    with pytest.raises(GridError, match="resolve it"):
        delta.occupancy_array()
    with pytest.raises(GridError):
        delta.to_submap()


def test_receiver_without_the_base_or_with_another_one_refuses():
    base, closed = open_and_closed()
    delta = make_delta(SubmapGrid.from_submap(closed, level=LEVEL), base, LEVEL)
    with pytest.raises(DeltaError) as err:
        resolve(delta, None)
    assert err.value.reason == "delta-base"
    older = dataclasses.replace(base, revision=1)
    with pytest.raises(DeltaError, match="holds revision 1") as err:
        resolve(delta, older)
    assert err.value.reason == "delta-base"
    other_cells = base.occupancy.copy()
    other_cells[0, 0] = 255 if other_cells[0, 0] != 255 else 0
    with pytest.raises(DeltaError, match="hash mismatch") as err:
        resolve(delta, dataclasses.replace(base, occupancy=other_cells))
    assert err.value.reason == "delta-base"


def test_a_rebuilt_envelope_with_a_forged_tag_does_not_verify():
    base, closed = open_and_closed()
    full = SubmapGrid.from_submap(closed, level=LEVEL)
    stored = encode(full, "r1", 5, 1.0, key=KEY)
    delta = make_delta(full, base, LEVEL)
    env = decode(encode_delta(stored, delta, key=KEY), key=KEY)
    # a receiver rebuilding at another level (as another zstd build might) gets other bytes
    wrong = env.body.model_copy(update={"base": env.body.base.model_copy(update={"level": 3})})
    env_wrong = dataclasses.replace(env, body=wrong)
    with pytest.raises(DecodeError) as err:
        decode(rebuild_full(env_wrong, resolve(wrong, base)), key=KEY)
    assert err.value.reason == "signature"


def test_delta_frames_are_size_checked_before_anything_is_decompressed():
    base, closed = open_and_closed()
    full = SubmapGrid.from_submap(closed, level=LEVEL)
    delta = make_delta(full, base, LEVEL)
    body = delta.model_dump(mode="python")
    body["occupancy"] = full.vertical  # a frame declaring the wrong size
    data = msgpack.packb({"v": 1, "k": "submap_grid", "s": "r1", "n": 1, "t": 0.0,
                          "b": msgpack.packb(body, use_bin_type=True)}, use_bin_type=True)
    with pytest.raises(DecodeError) as err:
        decode(data)
    assert err.value.reason == "grid"
    # a damaged frame fails zstd's checksum when resolved
    frame = bytearray(delta.occupancy)
    frame[len(frame) // 2] ^= 0x55
    garbled = delta.model_copy(update={"occupancy": bytes(frame)})
    with pytest.raises(DeltaError) as derr:
        resolve(garbled, base)
    assert derr.value.reason == "grid"


def test_no_delta_when_the_grids_cannot_line_up_or_the_base_is_not_older():
    base, closed = open_and_closed()
    full = SubmapGrid.from_submap(closed, level=LEVEL)
    half_cell = dataclasses.replace(base, origin=(base.origin[0] + 0.05, base.origin[1]))
    assert make_delta(full, half_cell, LEVEL) is None
    assert make_delta(full, dataclasses.replace(base, resolution=0.05), LEVEL) is None
    assert make_delta(full, dataclasses.replace(base, revision=3), LEVEL) is None
    assert make_delta(full, dataclasses.replace(base, id=SubmapId("r1", 8)), LEVEL) is None


def test_recut_shifts_and_pads():
    ch = np.arange(6, dtype=np.uint8).reshape(2, 3)
    out = recut(ch, (0.0, 0.0), (-0.1, 0.1), 0.1, (2, 4), fill=9)  # one right, one down
    np.testing.assert_array_equal(out, [[9, 3, 4, 5], [9, 9, 9, 9]])
    assert recut(ch, (0.0, 0.0), (0.05, 0.0), 0.1, (2, 3), fill=0) is None


def test_encode_delta_refuses_a_delta_of_another_grid():
    base, closed = open_and_closed()
    full = SubmapGrid.from_submap(closed, level=LEVEL)
    delta = make_delta(full, base, LEVEL)
    other = encode(SubmapGrid.from_submap(base, level=LEVEL), "r1", 3, 0.0)
    with pytest.raises(ValueError, match="does not match"):
        encode_delta(other, delta)


def test_optional_fields_at_their_default_are_not_sent_and_old_bodies_still_decode():
    pose = RobotPose(robot="r2", submap_seq=9, pose=(1.0, 2.0, 3.0), stamp=140.5)
    slim = encode(pose, "r2", 7, 140.5)
    # what older builds sent: every field, the unused global pose as nil
    body = msgpack.packb(pose.model_dump(mode="python"), use_bin_type=True)
    old = msgpack.packb({"v": 1, "k": "robot_pose", "s": "r2", "n": 7, "t": 140.5, "b": body},
                        use_bin_type=True)
    assert len(slim) < len(old)
    # robot (= the sender), stamp (= the envelope's) and the unused global pose are implied
    sent = msgpack.unpackb(msgpack.unpackb(slim)["b"])
    assert sorted(sent) == ["pose", "submap_seq"]
    assert decode(slim).body == decode(old).body == pose
    # a pose whose stamp differs from the envelope's, sent by another agent, keeps both
    other = msgpack.unpackb(msgpack.unpackb(encode(pose, "gcs", 8, 150.0))["b"])
    assert other["stamp"] == 140.5 and other["robot"] == "r2"
    assert decode(encode(pose, "gcs", 8, 150.0)).body == pose
    with_global = pose.model_copy(update={"global_pose": (300.0, -20.0, 1.5)})
    assert decode(encode(with_global, "r2", 8, 141.0)).body.global_pose == (300.0, -20.0, 1.5)
    assert envelope.PROTOCOL_VERSION == 1  # no version bump: old decoders read these bodies
