"""Messages and envelopes: every kind round-trips; each validation rule refuses what it names."""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest
import zstandard
from pydantic import ValidationError

from protocol import (
    Constraint,
    ConstraintSwitch,
    DecodeError,
    Digest,
    Lockdown,
    ReplayGuard,
    RobotPose,
    SubmapGrid,
    SubmapMeta,
    decode,
    encode,
    key_for,
    keys,
)
from protocol.channels import compress_channel
from protocol.digest import bucket_hash, digest_hash
from protocol.envelope import MAX_ENVELOPE_BYTES
from protocol.examples import example_keyed, example_messages, example_submap
from protocol.messages import MAX_GRID_SIDE
from protocol.submap import SubmapId

FLEET_KEY = b"0123456789abcdef-fleet-key"
EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
KEYED = example_keyed("f")


def reason(data, key_expr=None, key=None) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, key_expr, key=key)
    return info.value.reason


@pytest.mark.parametrize("key_expr,msg", KEYED, ids=[type(m).__name__ for _, m in KEYED])
@pytest.mark.parametrize("fleet_key", [None, FLEET_KEY], ids=["open", "signed"])
def test_every_message_round_trips(key_expr, msg, fleet_key):
    data = encode(msg, sender="r1", seq=77, stamp=12.5, key=fleet_key)
    env = decode(data, key_expr, key=fleet_key)
    assert env.body == msg and type(env.body) is type(msg)
    assert (env.kind, env.sender, env.seq, env.stamp) == (msg.KIND, "r1", 77, 12.5)
    assert env.signed is (fleet_key is not None)
    assert env.key_expr == key_expr
    assert keys.parse(key_expr)  # every example's key is a concrete key of the key-space


def test_every_model_and_constraint_kind_has_an_example():
    msgs = example_messages()
    assert {type(m) for m in msgs} == {SubmapMeta, SubmapGrid, Constraint, RobotPose, Lockdown,
                                       Digest, ConstraintSwitch}
    assert {m.kind for m in msgs if isinstance(m, Constraint)} == {"odometry", "gps", "match",
                                                                    "operator"}


def test_grid_round_trips_a_submap_exactly():
    sm = example_submap(width=130, height=70, seed=3)
    env = decode(encode(SubmapGrid.from_submap(sm), "r1", 1, 0.0))
    back = env.body.to_submap()
    np.testing.assert_array_equal(back.occupancy, sm.occupancy)
    np.testing.assert_array_equal(back.vertical, sm.vertical)
    assert (back.id, back.origin, back.resolution, back.stamp, back.closed, back.revision) == (
        sm.id, sm.origin, sm.resolution, sm.stamp, sm.closed, sm.revision)
    back.occupancy[0, 0] = 1  # the copy is the caller's own
    assert env.body.occupancy_array()[0, 0] == sm.occupancy[0, 0]


def test_angles_are_wrapped_and_numpy_inputs_accepted():
    c = Constraint(id="c", kind="match", frm=("r1", 1), to=SubmapId("r2", 2),
                   z=np.array([1.0, 2.0, 3 * math.pi]), information=np.eye(3), stamp=1,
                   origin="a")
    assert c.z[2] == pytest.approx(math.pi)
    assert RobotPose(robot="r", submap_seq=0, pose=(0, 0, -math.pi), stamp=0).pose[2] == math.pi


# --- the validation rules, one by one ---------------------------------------------------------

GOOD = dict(id="c1", kind="match", frm=("r1", 1), to=("r2", 2), z=(1.0, 2.0, 0.1),
            information=EYE, stamp=3.0, origin="gcs")


@pytest.mark.parametrize("change", [
    {"z": (math.nan, 0.0, 0.0)},
    {"z": (0.0, math.inf, 0.0)},
    {"z": (2e7, 0.0, 0.0)},
    {"stamp": math.nan},
    {"information": ((1.0, 0.5, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))},  # not symmetric
    {"information": ((1.0, 2.0, 0.0), (2.0, 1.0, 0.0), (0.0, 0.0, 1.0))},  # indefinite
    {"information": ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))},
    {"information": ((math.nan, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))},
    {"information": ((1.0, 0.0), (0.0, 1.0))},
    {"kind": "laser"},
    {"kind": "odometry"},  # odometry must stay on one robot
    {"to": None},  # a match needs both ends
    {"to": ("r1", 1)},  # a self-loop
    {"frm": ("r/1", 1)},
    {"frm": ("r1", -1)},
    {"id": "a/b"},
    {"id": ""},
    {"origin": "*"},
    {"score": math.inf},
    {"revision": -1},
    {"unknown_field": 1},
])
def test_constraint_rules(change):
    with pytest.raises(ValidationError):
        Constraint(**{**GOOD, **change})


def test_gps_is_unary_and_operator_may_be_either():
    with pytest.raises(ValidationError):
        Constraint(**{**GOOD, "kind": "gps"})
    assert Constraint(**{**GOOD, "kind": "gps", "to": None}).unary
    assert not Constraint(**{**GOOD, "kind": "operator"}).unary
    # a zero information matrix is positive semi-definite: it says "no information"
    Constraint(**{**GOOD, "information": ((0.0,) * 3,) * 3})


def grid_fields(**change):
    w, h = change.pop("width", 8), change.pop("height", 4)
    base = dict(robot="r1", seq=1, revision=0, stamp=1.0, width=w, height=h, resolution=0.1,
                origin=(0.0, 0.0), occupancy=compress_channel(np.zeros((h, w), np.uint8)),
                vertical=compress_channel(np.zeros((h, w), np.uint8)))
    return {**base, **change}


def zstd_header_claiming(size: int) -> bytes:
    """A zstd frame header declaring ``size`` content bytes, followed by one tiny RLE block."""
    descriptor = 0b1110_0000  # 8-byte content size, single segment
    block = (1 | (1 << 1) | (16 << 3)).to_bytes(3, "little") + b"\0"  # last, RLE, 16 bytes
    return struct.pack("<IB", 0xFD2FB528, descriptor) + struct.pack("<Q", size) + block


@pytest.mark.parametrize("change", [
    {"width": 0},
    {"height": MAX_GRID_SIDE + 1},
    {"resolution": 0.0},
    {"resolution": -0.1},
    {"origin": (math.nan, 0.0)},
    {"occupancy": b""},
    {"occupancy": b"not zstd at all"},
    {"occupancy": compress_channel(np.zeros((4, 9), np.uint8))},  # one column too many
    {"vertical": compress_channel(np.zeros((3, 8), np.uint8))},
    {"vertical": zstandard.ZstdCompressor(write_content_size=False).compress(bytes(32))},
    {"occupancy": compress_channel(np.zeros((4, 8), np.uint8)) + b"\0"},  # trailing bytes
    {"occupancy": compress_channel(np.zeros((4, 8), np.uint8))[:-2]},  # truncated
    {"occupancy": zstd_header_claiming(2**40)},  # a bomb: a terabyte declared
    {"occupancy": zstd_header_claiming(32)},  # declared right, but the block says 16 bytes
])
def test_grid_rules(change):
    with pytest.raises(ValidationError):
        SubmapGrid(**grid_fields(**change))


def test_grid_with_a_bomb_is_refused_on_the_wire_as_grid():
    good = SubmapGrid(**grid_fields())
    body = {**good.model_dump(), "occupancy": zstd_header_claiming(2**40)}
    data = msgpack.packb({"v": 1, "k": "submap_grid", "s": "r1", "n": 1, "t": 0.0,
                          "b": msgpack.packb(body)})
    assert reason(data) == "grid"


def test_meta_times_and_digest_consistency():
    with pytest.raises(ValidationError):
        SubmapMeta(robot="r1", seq=0, revision=0, opened=5.0, updated=4.0, width=1, height=1,
                   resolution=0.1, origin=(0, 0))
    entries = {keys.robot_pose("f", "r1"): 3}
    good = Digest.of("a", 0.0, entries)
    assert good.hash == digest_hash(entries) and good.compact().entries is None
    for bad in [dict(count=2), dict(hash="0" * 64), dict(hash="xyz"),
                dict(entries={"not/a/key": 1}, hash=digest_hash({"not/a/key": 1})),
                dict(prefix="magicmap/g/")]:
        with pytest.raises(ValidationError):
            Digest(**{**good.model_dump(), **bad})


# --- envelope checks --------------------------------------------------------------------------


def raw_envelope(**change) -> bytes:
    msg = example_messages()[0]
    outer = {"v": 1, "k": msg.KIND, "s": "r1", "n": 1, "t": 0.0,
             "b": msgpack.packb(msg.model_dump())}
    outer.update(change)
    return msgpack.packb({k: v for k, v in outer.items() if v is not ...})


def test_envelope_reasons():
    meta_key = key_for("f", example_messages()[0])
    assert decode(raw_envelope(), meta_key).body == example_messages()[0]
    assert reason(raw_envelope(v=2)) == "version"
    assert reason(raw_envelope(k="teleport")) == "kind"
    assert reason(raw_envelope(s="bad/sender")) == "envelope"
    assert reason(raw_envelope(n=-1)) == "envelope"
    assert reason(raw_envelope(n=True)) == "envelope"
    assert reason(raw_envelope(t=math.nan)) == "envelope"
    assert reason(raw_envelope(b=...)) == "envelope"
    assert reason(raw_envelope(x=1)) == "envelope"
    assert reason(raw_envelope(b=b"\xc1")) == "msgpack"
    assert reason(raw_envelope(b=msgpack.packb([1, 2]))) == "schema"
    assert reason(raw_envelope(b=msgpack.packb({"robot": "r1"}))) == "schema"
    assert reason(msgpack.packb([1, 2, 3])) == "envelope"
    assert reason(b"") == "size"
    assert reason(b"\x00" * (MAX_ENVELOPE_BYTES + 1)) == "size"
    assert reason(raw_envelope() + b"\x00") == "msgpack"  # trailing bytes
    assert reason("a string") == "envelope"
    # strict on the wire: no string-to-number coercion
    body = {**example_messages()[0].model_dump(), "seq": "3"}
    assert reason(raw_envelope(b=msgpack.packb(body))) == "schema"


def test_key_must_agree_with_body():
    meta = example_messages()[0]  # r1 / 3
    data = encode(meta, "r1", 1, 0.0)
    assert reason(data, keys.submap_meta("f", "r1", 4)) == "key-mismatch"
    assert reason(data, keys.submap_meta("f", "r2", 3)) == "key-mismatch"
    assert reason(data, keys.submap_grid("f", "r1", 3)) == "key-mismatch"
    assert reason(data, "magicmap/f/robots/r1/submaps/*/meta") == "key-mismatch"
    assert reason(data, "garbage") == "key-mismatch"
    match = next(m for m in example_messages() if getattr(m, "kind", "") == "match")
    data = encode(match, "gcs", 1, 0.0)
    assert decode(data, keys.constraint("f", match.frm.robot, match.id))
    assert reason(data, keys.constraint("f", match.to.robot, match.id)) == "key-mismatch"
    assert reason(data, keys.constraint("f", match.frm.robot, "other")) == "key-mismatch"
    assert reason(data, keys.operator_constraint("f", match.id)) == "key-mismatch"
    op = next(m for m in example_messages() if getattr(m, "kind", "") == "operator")
    data = encode(op, "gcs", 1, 0.0)
    assert reason(data, keys.constraint("f", op.frm.robot, op.id)) == "key-mismatch"
    digest = next(m for m in example_messages("f") if isinstance(m, Digest))
    data = encode(digest, "gcs", 1, 0.0)
    assert decode(data, keys.agent_digest("f", digest.agent))
    assert reason(data, keys.agent_digest("f", "r9")) == "key-mismatch"
    assert reason(data, keys.agent_digest("g", digest.agent)) == "key-mismatch"  # other fleet


def test_signatures():
    msg = example_messages()[6]
    signed = encode(msg, "r2", 5, 1.0, key=FLEET_KEY)
    unsigned = encode(msg, "r2", 5, 1.0)
    assert reason(unsigned, key=FLEET_KEY) == "unsigned"
    assert reason(signed, key=b"another-fleet-key-of-16") == "signature"
    assert not decode(signed).signed  # without a key the tag is carried but not trusted
    # a receiver with the key rejects any change to any signed field
    outer = msgpack.unpackb(signed)
    for field, value in [("s", "r3"), ("n", 6), ("t", 2.0), ("k", "lockdown")]:
        forged = msgpack.packb({**outer, field: value})
        assert reason(forged, key=FLEET_KEY) == "signature"
    with pytest.raises(ValueError):
        encode(msg, "r2", 5, 1.0, key=b"short")
    with pytest.raises(ValueError) as info:  # a misconfigured key is not the payload's fault
        decode(signed, key=b"short")
    assert not isinstance(info.value, DecodeError)


def test_encode_refuses_bad_arguments():
    msg = example_messages()[6]
    for args in [("bad/name", 1, 0.0), ("r1", -1, 0.0), ("r1", 2**63, 0.0),
                 ("r1", 1, math.nan), ("r1", True, 0.0)]:
        with pytest.raises(ValueError):
            encode(msg, *args)
    with pytest.raises(ValueError):
        encode({"robot": "r1"}, "r1", 1, 0.0)  # type: ignore[arg-type]


def test_replay_guard_window():
    g = ReplayGuard(window=8)
    assert g.accept("a", 10) and not g.accept("a", 10)
    assert g.accept("a", 7)  # late but inside the window: accepted once
    assert not g.accept("a", 7)
    assert g.accept("a", 20)
    assert not g.accept("a", 12)  # now older than the window
    assert g.accept("a", 13) and g.accept("a", 19) and not g.accept("a", 19)
    assert g.accept("b", 1)  # senders are independent
    assert g.highest("a") == 20
    env = decode(encode(example_messages()[6], "r2", 3, 0.0))
    assert g.check(env) is env
    with pytest.raises(DecodeError) as info:
        g.check(env)
    assert info.value.reason == "replay"
    g.forget("r2")
    assert g.check(env) is env


def test_replay_guard_memory_is_bounded():
    g = ReplayGuard(window=4, max_senders=3)
    for s in "abcd":
        g.accept(s, 1)
    assert g.highest("a") is None and g.highest("d") == 1


def test_digest_bucket_summary_must_add_up():
    buckets = {"robots/r1/": {"magicmap/f/robots/r1/submaps/0/meta": 2,
                              "magicmap/f/robots/r1/submaps/0/grid": 2},
               "operator/": {"magicmap/f/operator/constraints/o1": 0}, "robots/r2/": {}}
    d = Digest.summary("a", 0.0, buckets, prefix="magicmap/f/")
    assert d.count == 3 and d.entries is None
    assert d.buckets == {"robots/r1/": (2, bucket_hash(buckets["robots/r1/"])),
                         "operator/": (1, bucket_hash(buckets["operator/"]))}
    assert d.hash == digest_hash({k: r for b in buckets.values() for k, r in b.items()})
    # survives the envelope (msgpack turns the pairs into lists)
    assert decode(encode(d, sender="a", seq=1, stamp=0.0)).body == d
    for bad in [dict(count=4), dict(buckets={"robots/r1/": (3, "0" * 15)}),
                dict(entries={}, count=0, hash=digest_hash({}))]:
        with pytest.raises(ValidationError):
            Digest(**{**d.model_dump(), **bad})


def test_packed_digest_round_trips_and_rejects_what_does_not_unpack():
    prefix = "magicmap/f/robots/r1/"
    entries = {f"{prefix}submaps/{i}/{part}": i % 3 for i in range(60) for part in ("meta", "grid")}
    d = Digest.packed_of("a", 0.0, entries, prefix=prefix)
    assert d.entries is None and d.all_entries() == entries
    listed = Digest.of("a", 0.0, entries, prefix=prefix)
    wire = encode(d, sender="a", seq=1, stamp=0.0)
    assert len(wire) < len(encode(listed, sender="a", seq=1, stamp=0.0)) / 4
    back = decode(wire).body
    assert back.all_entries() == entries and back.hash == listed.hash
    assert back.compact().all_entries() is None
    other = Digest.packed_of("a", 0.0, {f"{prefix}submaps/0/meta": 1}, prefix=prefix)
    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * (64 << 20))
    for bad in [dict(packed=b"not zstd"), dict(count=119),  # wrong count
                dict(hash=other.hash),  # hash of other entries
                dict(packed=other.packed),  # entries of another digest
                dict(packed=bomb),  # declares far more than any digest needs
                dict(entries=entries)]:  # both forms at once
        with pytest.raises(ValidationError):
            Digest(**{**d.model_dump(), **bad})
    outside = zstandard.ZstdCompressor(write_content_size=True).compress(
        msgpack.packb({"../../x": 1}))
    with pytest.raises(ValidationError):
        Digest(agent="a", stamp=0.0, prefix=prefix, count=1, hash=digest_hash({}),
               packed=outside)
