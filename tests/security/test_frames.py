"""Frames (``protocol.frames``): envelopes of one sender under one signature, each opened and
authorised alone against the roster; forged, swapped, re-signed or mixed-up frames refused."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import zstandard

from agent.security.material import load_fleet_roster, load_signer, new_fleet_material
from agent.security.signing import FleetGate
from protocol import envelope, frames, keys
from protocol.errors import DecodeError
from protocol.examples import example_keyed

FLEET = "f"
PREFIX = f"magicmap/{FLEET}/"


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    m = new_fleet_material(tmp_path_factory.mktemp("k") / "keys", FLEET,
                           {"gcs": "master", "r1": "robot", "r2": "robot"})
    return m, {a: load_signer(m.signing_key(a), a) for a in ("gcs", "r1", "r2")}


def _own(robot: str):
    """Example messages a robot publishes under its own keys, as (key, message)."""
    out = []
    for k, m in example_keyed(FLEET):
        p = keys.parse(k)
        if p.kind in (keys.Kind.ROBOT_POSE, keys.Kind.SUBMAP_META, keys.Kind.SUBMAP_GRID) \
                and p.robot == "r1":
            out.append((k, m))
    assert len(out) >= 3
    return out


def _entries(signer, seq0: int = 1):
    return [(k, envelope.encode(m, signer.agent, seq0 + i, 1.0, signer=signer))
            for i, (k, m) in enumerate(_own("r1"))]


def test_a_signed_frame_opens_into_envelopes_that_verify_alone(fleet):
    m, s = fleet
    entries = _entries(s["r1"])
    data = frames.seal("r1", PREFIX, entries, s["r1"])
    assert len(data) < sum(len(k) + len(e) for k, e in entries)  # one signature, not three
    sender, out = frames.open_frame(data, PREFIX)
    assert sender == "r1" and [k for k, _ in out] == [k for k, _ in entries]
    gate = FleetGate(load_fleet_roster(m.root))
    for (k, proofed), (_, original) in zip(out, entries, strict=True):
        env = gate.open(proofed, k, "live")
        assert env.body == envelope.decode(original, key_expr=k).body and env.signed
        # self-contained: a store holding it serves it, and a fresh receiver checks it alone
        assert FleetGate(load_fleet_roster(m.root)).open(proofed, k, "resync").sender == "r1"


def _lockdowns(signer, n: int):
    lock = next(m for k, m in example_keyed(FLEET) if keys.parse(k).kind is keys.Kind.LOCKDOWN)
    out = []
    for i in range(n):
        body = lock.model_copy(update={"seq": i, "pose": (100.0 + i / 7, -3.0 * i, i / 11)})
        k = keys.lockdown(FLEET, body.robot, i)
        out.append((k, envelope.encode(body, signer.agent, 1000 + i, 1.0, signer=signer)))
    return out


def test_a_compressed_frame_opens_as_the_same_envelopes(fleet):
    m, s = fleet
    entries = _lockdowns(s["gcs"], 32)
    plain = frames.seal("gcs", PREFIX, entries, s["gcs"])
    packed = frames.seal("gcs", PREFIX, entries, s["gcs"], compress=True)
    # a burst of lockdowns repeats everything but the poses: well under half the bytes
    assert len(packed) < 0.5 * len(plain)
    assert frames.open_frame(packed, PREFIX) == frames.open_frame(plain, PREFIX)
    gate = FleetGate(load_fleet_roster(m.root))
    for (k, proofed), (_, original) in zip(frames.open_frame(packed, PREFIX)[1], entries,
                                           strict=True):
        assert gate.open(proofed, k, "live").body == envelope.decode(original, key_expr=k).body
    # what zstd cannot shrink (already-compressed cells) goes as it is
    noise = [(PREFIX + "robots/r1/submaps/0/grid", np.random.default_rng(0).bytes(4000))]
    assert frames.seal("r1", PREFIX, noise, None, compress=True) == frames.seal(
        "r1", PREFIX, noise, None)


def test_a_compressed_frame_is_bounded_before_it_is_decompressed(fleet):
    _, s = fleet
    packed = frames.seal("gcs", PREFIX, _lockdowns(s["gcs"], 8), s["gcs"], compress=True)
    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(b"\x00" * (17 << 20))
    unsized = zstandard.ZstdCompressor(write_content_size=False).compress(
        msgpack.packb([1, "gcs", None, [["k", b"x"]]]))
    twice = zstandard.ZstdCompressor(write_content_size=True).compress(packed)
    for bad in (bomb, unsized, packed[:-5], packed + b"\x00", twice):
        with pytest.raises(DecodeError) as e:
            frames.open_frame(bad, PREFIX)
        assert e.value.reason == "frame"


def test_an_unsigned_frame_carries_envelopes_as_they_are(fleet):
    entries = [(k, envelope.encode(m, "r1", i + 1, 1.0)) for i, (k, m) in enumerate(_own("r1"))]
    assert frames.open_frame(frames.seal("r1", PREFIX, entries, None), PREFIX)[1] == entries
    m, _ = fleet
    with pytest.raises(DecodeError) as e:
        FleetGate(load_fleet_roster(m.root)).open(entries[0][1], entries[0][0])
    assert e.value.reason == "unsigned"


def _reject(gate, key, data) -> str:
    with pytest.raises(DecodeError) as e:
        gate.open(data, key, "live")
    return e.value.reason


def test_forged_frames_are_refused(fleet):
    m, s = fleet
    gate = FleetGate(load_fleet_roster(m.root))
    entries = _entries(s["r1"], seq0=100)
    # r2 signs a frame of r1's envelopes: refused under r1's key
    forged = frames.seal("r1", PREFIX, entries, s["r2"])  # r2's key, r1's name
    _, out = frames.open_frame(forged, PREFIX)
    assert {_reject(gate, k, d) for k, d in out} == {"signature"}
    # a genuine frame with one envelope swapped for another: its digest is not in the proof
    _, good = frames.open_frame(frames.seal("r1", PREFIX, entries, s["r1"]), PREFIX)
    outer = msgpack.unpackb(good[0][1], raw=False)
    outer["n"] += 1  # a changed head
    assert _reject(gate, good[0][0], msgpack.packb(outer, use_bin_type=True)) == "signature"
    outer = msgpack.unpackb(good[1][1], raw=False)
    outer["p"][2] = 0  # pointed at another envelope's digest
    assert _reject(gate, good[1][0], msgpack.packb(outer, use_bin_type=True)) == "signature"
    outer["p"][2] = 7  # outside the proof
    assert _reject(gate, good[1][0], msgpack.packb(outer, use_bin_type=True)) == "envelope"
    # the genuine ones open (once: the replay window still holds per envelope)
    assert [gate.open(d, k, "live").seq for k, d in good] == [100, 101, 102]
    assert {_reject(gate, k, d) for k, d in good} == {"replay"}


def test_a_robot_frame_cannot_carry_what_the_robot_may_not_publish(fleet):
    m, s = fleet
    gate = FleetGate(load_fleet_roster(m.root))
    lock = [(k, msg) for k, msg in example_keyed(FLEET)
            if keys.parse(k).kind is keys.Kind.LOCKDOWN][0]
    entries = [(lock[0], envelope.encode(lock[1], "r1", 500, 1.0, signer=s["r1"]))]
    _, out = frames.open_frame(frames.seal("r1", PREFIX, entries, s["r1"]), PREFIX)
    assert _reject(gate, *out[0]) == "unauthorised"


@pytest.mark.parametrize("bad", [
    b"", b"\xc1", msgpack.packb([2, "r1", None, [["k", b"x"]]]),
    msgpack.packb([1, "r1", b"s", [["k", b"x"]]]), msgpack.packb([1, "r1", None, []]),
    msgpack.packb([1, "r/1", None, [["k", b"x"]]]), msgpack.packb([1, "r1", None, [["k"]]]),
    msgpack.packb([1, "r1", None, [["k", b"x"]] * 33]),
    msgpack.packb([1, "r1", b"s" * 64, [["k", b"\x93\x01\x02\x03"]]]),
])
def test_malformed_frames_raise_a_frame_error(bad):
    with pytest.raises(DecodeError) as e:
        frames.open_frame(bad, PREFIX)
    assert e.value.reason == "frame"


@pytest.mark.parametrize("proof", [
    "x", [b"s" * 64, b"d" * 16], [b"s" * 63, b"d" * 16, 0], [b"s" * 64, b"d" * 15, 0],
    [b"s" * 64, b"", 0], [b"s" * 64, b"d" * 16 * 33, 0], [b"s" * 64, b"d" * 16, -1],
    [b"s" * 64, b"d" * 16, True], [b"s" * 64, b"d" * 32, 2],
])
def test_a_malformed_frame_proof_is_an_envelope_error(fleet, proof):
    m, s = fleet
    k, msg = _own("r1")[0]
    outer = msgpack.unpackb(envelope.encode(msg, "r1", 900, 1.0), raw=False)
    outer["p"] = proof
    assert _reject(FleetGate(load_fleet_roster(m.root)), k,
                   msgpack.packb(outer, use_bin_type=True)) == "envelope"
    outer["h"] = b"s" * 64  # both a signature and a proof
    outer["p"] = [b"s" * 64, b"d" * 16, 0]
    assert _reject(FleetGate(load_fleet_roster(m.root)), k,
                   msgpack.packb(outer, use_bin_type=True)) == "envelope"
