"""Fault rules applied by the transport over real Zenoh on loopback: link-down windows drop both
ways and recover (whichever end of a link has the file), partitions, drop statistics, caps."""

from __future__ import annotations

import asyncio

import pytest

from agent.transport import MessageClass
from agent.transport.faults import parse_fault_plan
from tests.support.transport_helpers import (
    FastClock,
    ManualClock,
    close_all,
    declarations_reached,
    start_fleet,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)

DOWN = parse_fault_plan({"link_down": [{"agent": "b", "start_s": 10.0, "end_s": 20.0}]})


class Inbox:
    def __init__(self) -> None:
        self.keys: list[str] = []

    def __call__(self, key: str, payload: bytes) -> None:
        self.keys.append(key.rsplit("/", 1)[-1])


async def _wire(ts):
    inboxes = {}
    for t in ts:
        inboxes[t.agent_id] = Inbox()
        t.subscribe(t.prefix + "msg/**", inboxes[t.agent_id])
    for x in ts:
        for y in ts:
            if x is not y:
                await declarations_reached(x, y)
    return inboxes


async def _send(t, name):
    t.publish(t.prefix + f"msg/{t.agent_id}/{name}", b"x", MessageClass.CONTROL, replace=False)
    assert await t.flush(5.0)


@pytest.mark.parametrize("who_has_the_file", ["everyone", "only a", "only b"])
def test_link_down_window_drops_both_ways_and_recovers(who_has_the_file):
    async def main():
        clock = ManualClock(5.0)
        holders = {"everyone": "abc", "only a": "a", "only b": "b"}[who_has_the_file]
        plans = {x: (DOWN if x in holders else None) for x in "abc"}
        a, b, c = await start_fleet(["a", "b", "c"], clock=clock, faults=plans, budget_bps=None)
        box = await _wire([a, b, c])
        b_answers = []

        async def answer(key, params):
            b_answers.append(clock.now())
            return [(key, b"digest")]

        b.queryable(b.prefix + "agents/b/digest", answer)
        await declarations_reached(a, b)

        # Before the window: a <-> b both ways.
        await _send(a, "before")
        await _send(b, "before-b")
        assert await wait_until(lambda: "before" in box["b"].keys and "before-b" in box["a"].keys)

        # Inside the window: nothing between a and b, in either direction; a still reaches c.
        clock.t = 15.0
        await _send(a, "during")
        await _send(b, "during-b")
        assert await wait_until(lambda: "during" in box["c"].keys)
        assert await a.get(a.prefix + "agents/b/digest", 1.0) == []
        await asyncio.sleep(0.3)  # let anything that would wrongly arrive arrive
        assert "during" not in box["b"].keys
        assert "during-b" not in box["a"].keys
        if "a" in holders:
            assert await wait_until(lambda: "b" not in a.members(), 2.0)

        # After the window the link is back, both ways.
        clock.t = 25.0
        await _send(a, "after")
        await _send(b, "after-b")
        assert await wait_until(lambda: "after" in box["b"].keys and "after-b" in box["a"].keys)
        assert await a.get(a.prefix + "agents/b/digest", 2.0) == [(a.prefix + "agents/b/digest",
                                                                   b"digest")]
        assert b_answers == [25.0]  # the query inside the window never reached b's handler
        assert await wait_until(lambda: "b" in a.members(), 2.0)
        # Counters say where the rule acted.
        if "b" in holders:
            assert b.stats()["classes"]["CONTROL"]["dropped_fault"] >= 1  # at send
        dropped_rx = a.stats()["classes"]["CONTROL"]["dropped_rx_fault"] + b.stats()[
            "classes"]["CONTROL"]["dropped_rx_fault"]
        assert dropped_rx >= 1
        await close_all([a, b, c])

    asyncio.run(main())


def test_partition_between_groups():
    async def main():
        clock = ManualClock(0.0)
        plan = parse_fault_plan({"partition": [
            {"groups": [["a", "b"], ["c", "d"]], "start_s": 10, "end_s": 20}]})
        ts = await start_fleet(["a", "b", "c", "d"], clock=clock, faults=plan, budget_bps=None)
        a, b, c, d = ts
        box = await _wire(ts)
        clock.t = 12.0
        await _send(a, "a1")
        await _send(c, "c1")
        assert await wait_until(lambda: "a1" in box["b"].keys and "c1" in box["d"].keys)
        assert await wait_until(lambda: a.members() == {"b"} and c.members() == {"d"}, 2.0)
        await asyncio.sleep(0.3)
        assert "a1" not in box["c"].keys + box["d"].keys
        assert "c1" not in box["a"].keys + box["b"].keys
        clock.t = 20.0
        await _send(a, "a2")
        assert await wait_until(lambda: all("a2" in box[x].keys for x in "bcd"))
        assert await wait_until(lambda: a.members() == {"b", "c", "d"}, 2.0)
        await close_all(ts)

    asyncio.run(main())


@pytest.mark.parametrize("who_has_the_file", ["receiver", "sender"])
def test_drop_fraction_statistics_over_zenoh(who_has_the_file):
    async def main():
        plan = parse_fault_plan({"seed": 11, "drop": [{"fraction": 0.3}]})
        plans = {"a": plan if who_has_the_file == "sender" else None,
                 "b": plan if who_has_the_file == "receiver" else None}
        a, b = await start_fleet(["a", "b"], clock=ManualClock(1.0), faults=plans,
                                 budget_bps=None)
        got = []
        b.subscribe(b.prefix + "m/**", lambda k, p: got.append(k))
        await declarations_reached(a, b)
        n = 400
        for i in range(n):
            a.publish(a.prefix + f"m/{i}", b"x" * 20, MessageClass.POSE, replace=False)
        assert await a.flush(10.0)
        end = a.prefix + "m/end"
        # The end marker may itself be dropped: resend until it arrives (ordering is FIFO).
        for _ in range(50):
            a.publish(end, b"", MessageClass.POSE, replace=False)
            await a.flush(2.0)
            if await wait_until(lambda: end in got, 0.1):
                break
        received = len([k for k in got if k != end])
        # Binomial(400, 0.7): mean 280, sd ~9.2; 5 sd.
        assert abs(received - 280) < 46, received
        assert b.stats()["classes"]["POSE"]["dropped_rx_fault"] >= n - received
        await close_all([a, b])

    asyncio.run(main())


def test_bandwidth_cap_slows_the_sender_inside_its_window_only():
    async def main():
        clock = FastClock(scale=40.0)
        plan = parse_fault_plan({"bandwidth_cap": [{"agent": "a", "bps": 8000.0,
                                                    "start_s": 0.0, "end_s": 1e9}]})
        (a,) = await start_fleet(["a"], clock=clock, faults=plan, budget_bps=64_000.0,
                                 burst_bits=8000.0, hold_when_alone=False)
        t0 = clock.now()
        for i in range(20):
            a.publish(a.prefix + f"g/{i}", b"x" * 1000, MessageClass.GRID)
        assert await a.flush(20.0)
        capped = clock.now() - t0
        bits = 8 * a.stats()["classes"]["GRID"]["sent_bytes"]
        # At the 8 kbit/s cap (not the 64 kbit/s budget), less the initial full bucket.
        assert capped >= (bits - 8000.0) / 8000.0 * 0.95
        await a.close()

    asyncio.run(main())
