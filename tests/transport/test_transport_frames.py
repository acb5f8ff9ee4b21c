"""Frames over real Zenoh sessions on loopback: messages sent within ``frame_linger_s`` share
one put under one signature; the receiver gets each envelope on its own key, with a frame proof
that opens against the roster; a frame's bytes are counted once; a message alone goes plainly;
a bad frame is dropped and counted, a frame under another agent's name refused."""

from __future__ import annotations

import asyncio

import pytest

from agent.security.material import load_fleet_roster, load_signer, new_fleet_material
from agent.security.signing import FleetGate
from agent.transport import MessageClass
from protocol import envelope, frames, keys
from protocol.examples import example_keyed
from tests.support.transport_helpers import (
    close_all,
    declarations_reached,
    start_fleet,
    unique_fleet,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)


def _r1_messages(fleet: str):
    out = [(k, m) for k, m in example_keyed(fleet)
           if keys.parse(k).kind in (keys.Kind.ROBOT_POSE, keys.Kind.SUBMAP_META,
                                     keys.Kind.SUBMAP_GRID) and keys.parse(k).robot == "r1"]
    assert len(out) >= 3
    return out


def test_messages_of_one_linger_share_one_signed_put(tmp_path):
    fleet = unique_fleet()
    m = new_fleet_material(tmp_path / "keys", fleet, {"r1": "robot", "gcs": "master"})
    signer = load_signer(m.signing_key("r1"), "r1")

    async def main():
        a, b = await start_fleet(["r1", "gcs"], fleet=fleet, budget_bps=None,
                                 frame_linger_s=0.3)
        a._frames.signer = lambda: signer
        got: list[tuple[str, bytes]] = []
        b.subscribe(b.prefix + "robots/**", lambda k, p: got.append((k, p)))
        b.subscribe(b.prefix + "robots/*/pose", lambda k, p: got.append(("pose", p)))
        await declarations_reached(a, b)
        sent = []
        for i, (k, msg) in enumerate(_r1_messages(fleet)):
            data = envelope.encode(msg, "r1", i + 1, 1.0, signer=signer)
            sent.append((k, data))
            a.publish(k, data, MessageClass.POSE if "pose" in k else MessageClass.CONTROL)
        assert await a.flush(5.0)
        n = len(sent)
        assert await wait_until(lambda: len(got) == n + 1)
        sa, sb = a.stats(), b.stats()
        assert (sa["frames_sent"], sa["framed_messages"], sb["frames_received"]) == (1, n, 1)
        gate = FleetGate(load_fleet_roster(m.root))
        by_key = {k: p for k, p in got if k != "pose"}
        assert set(by_key) == {k for k, _ in sent}
        for k, data in sent:
            env = gate.open(by_key[k], k, "live")
            assert env.body == envelope.decode(data, key_expr=k).body
        # one signature for all: the frame is smaller than the plain puts would have been
        plain = sum(len(k) + len(d) for k, d in sent)
        sent_bytes = sum(c["sent_bytes"] for c in sa["classes"].values())
        assert sent_bytes < plain - (n - 1) * 64
        assert sum(v["messages"] for v in sa["by_kind"].values()) == n
        assert sum(v["bytes"] for v in sa["by_kind"].values()) == sent_bytes
        # a message alone after the linger goes as a plain put, signature and all
        got.clear()
        a.publish(sent[0][0], sent[0][1], MessageClass.POSE)
        assert await a.flush(5.0)
        assert await wait_until(lambda: len(got) == 1)
        assert got[0][1] == sent[0][1] and a.stats()["frames_sent"] == 1
        # a malformed frame and one under another agent's name: dropped, counted
        a._session.put(a.prefix + "frames/r1", b"\x93junk")
        a._session.put(a.prefix + "frames/gcs", frames.seal("r1", a.prefix, sent, signer))
        assert await wait_until(lambda: b.stats()["rx_bad_frames"] == 2)
        assert len(got) == 1
        await close_all([a, b])

    asyncio.run(main())


def test_unsigned_frames_in_an_insecure_fleet():
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None, frame_linger_s=0.2)
        got: list[tuple[str, bytes]] = []
        b.subscribe(b.prefix + "robots/**", lambda k, p: got.append((k, p)))
        await declarations_reached(a, b)
        keys_ = [a.prefix + f"robots/a/submaps/{i}/meta" for i in range(40)]
        for i, k in enumerate(keys_):
            a.publish(k, bytes([i]) * (10 + i), MessageClass.CONTROL, replace=False)
        assert await a.flush(5.0)
        assert await wait_until(lambda: len(got) == 40)
        assert got == [(k, bytes([i]) * (10 + i)) for i, k in enumerate(keys_)]
        assert a.stats()["frames_sent"] == 2  # at most frame_max_messages (32) in one
        await close_all([a, b])

    asyncio.run(main())


def test_another_senders_envelope_goes_alone_and_the_rest_in_a_frame(tmp_path):
    """The GCS signs operator input as the operator: that envelope cannot share the GCS's
    frame; it goes as a plain put, signature and all, and the GCS's own share one."""
    fleet = unique_fleet()
    m = new_fleet_material(tmp_path / "keys", fleet, {"r1": "robot", "gcs": "master",
                                                      "ops": "operator"})
    r1, ops = (load_signer(m.signing_key(a), a) for a in ("r1", "ops"))

    async def main():
        a, b = await start_fleet(["r1", "gcs"], fleet=fleet, budget_bps=None,
                                 frame_linger_s=0.3)
        a._frames.signer = lambda: r1
        got: list[tuple[str, bytes]] = []
        b.subscribe(b.prefix + "**", lambda k, p: got.append((k, p)))
        await declarations_reached(a, b)
        msgs = _r1_messages(fleet)
        sent = [(k, envelope.encode(msg, "r1", i + 1, 1.0, signer=r1))
                for i, (k, msg) in enumerate(msgs)]
        foreign = (sent[0][0], envelope.encode(msgs[0][1], "ops", 7, 1.0, signer=ops))
        for k, data in [sent[0], foreign, *sent[1:]]:
            a.publish(k, data, MessageClass.CONTROL, replace=False)
        assert await a.flush(5.0)
        assert await wait_until(lambda: len(got) == len(sent) + 1)
        assert foreign in got  # as it was put, its own signature on it
        s = a.stats()
        assert (s["frames_sent"], s["framed_messages"]) == (1, len(sent))
        await close_all([a, b])

    asyncio.run(main())


def test_operator_input_closes_the_waiting_frame_at_once():
    """Poses wait up to the linger for company; an operator constraint joining them sends the
    frame now (with a 9 s linger, the messages arrive long before it would have ended)."""
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None, frame_linger_s=9.0)
        got: list[str] = []
        b.subscribe(b.prefix + "**", lambda k, p: got.append(k))
        await declarations_reached(a, b)
        pose = keys.robot_pose(a.fleet, "a")
        a.publish(pose, b"p" * 40, MessageClass.POSE)
        await asyncio.sleep(0.5)
        assert got == []  # waiting for company
        edit = keys.operator_constraint(a.fleet, "c1")
        a.publish(edit, b"o" * 40, MessageClass.CONTROL, replace=False)
        assert await wait_until(lambda: len(got) == 2, timeout_s=4.0)
        assert set(got) == {pose, edit} and a.stats()["frames_sent"] == 1
        await close_all([a, b])

    asyncio.run(main())
