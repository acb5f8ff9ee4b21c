"""Transport over real Zenoh sessions on loopback: pub/sub through the budget, priorities,
replacement, byte counts, queryable/get and liveliness membership."""

from __future__ import annotations

import asyncio

import pytest

from agent.transport import MessageClass, Transport, TransportError, TransportOptions
from agent.transport.wire import decode_attachment
from tests.support.transport_helpers import (
    FastClock,
    close_all,
    declarations_reached,
    start_fleet,
    unique_fleet,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)


def run(coro):
    return asyncio.run(coro)


def test_pubsub_delivers_in_order_and_counts_bytes():
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None)
        got: list[tuple[str, bytes]] = []
        b.subscribe(b.prefix + "robots/**", lambda k, p: got.append((k, p)))
        await declarations_reached(a, b)
        keys = [a.prefix + f"robots/a/submaps/{i}/meta" for i in range(20)]
        for i, k in enumerate(keys):
            a.publish(k, bytes([i]) * (10 + i), MessageClass.CONTROL, replace=False)
        assert await a.flush(5.0)
        assert await wait_until(lambda: len(got) == 20)
        assert [k for k, _ in got] == keys
        assert [p for _, p in got] == [bytes([i]) * (10 + i) for i in range(20)]
        sa, sb = a.stats(), b.stats()
        ctl_a, ctl_b = sa["classes"]["CONTROL"], sb["classes"]["CONTROL"]
        assert ctl_a["sent_messages"] == 20
        payload_and_keys = sum(len(k) + 10 + i for i, k in enumerate(keys))
        # Sent bytes are key + payload + the attachment (a few dozen bytes each).
        assert payload_and_keys < ctl_a["sent_bytes"] < payload_and_keys + 20 * 40
        assert ctl_b["received_messages"] == 20
        assert ctl_b["received_bytes"] == payload_and_keys
        assert sa["classes"]["GRID"]["sent_messages"] == 0
        # the same bytes by what the keys name: here all submap metas
        assert sa["by_kind"] == {"submap_meta": {"messages": 20,
                                                 "bytes": ctl_a["sent_bytes"]}}
        await close_all([a, b])

    run(main())


def test_handler_runs_on_the_event_loop_and_errors_are_contained():
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None)
        loop = asyncio.get_running_loop()
        seen = []

        def bad(key, payload):
            raise RuntimeError("boom")

        async def good(key, payload):
            # Running inside the loop: get_running_loop works and is *our* loop.
            seen.append(asyncio.get_running_loop() is loop)

        b.subscribe(b.prefix + "x/**", bad)
        b.subscribe(b.prefix + "x/**", good)
        await declarations_reached(a, b)
        for i in range(3):
            a.publish(a.prefix + f"x/{i}", b"p", MessageClass.POSE)
        assert await wait_until(lambda: len(seen) == 3)
        assert seen == [True, True, True]
        assert b.stats()["handler_errors"] == 3
        await close_all([a, b])

    run(main())


def test_priority_and_replacement_under_a_tight_budget():
    async def main():
        # 8 kbit/s of clock time, clock 20x faster than the wall: 1 kB messages go at ~20/s wall.
        clock = FastClock(scale=20.0)
        a, b = await start_fleet(["a", "b"], clock=clock, budget_bps=8000.0, burst_bits=8000.0)
        got: list[tuple[str, bytes]] = []
        b.subscribe(b.prefix + "**", lambda k, p: got.append((k, p)))
        await declarations_reached(a, b)
        grid = a.prefix + "robots/a/submaps/0/grid"
        # Empty the bucket so what follows must queue.
        a.publish(a.prefix + "robots/a/submaps/9/grid", b"f" * 900, MessageClass.GRID)
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        for rev in range(5):  # five revisions of one open submap: only the newest survives
            a.publish(grid, b"r%d" % rev + b"g" * 900, MessageClass.GRID)
        a.publish(a.prefix + "robots/a/pose", b"p" * 50, MessageClass.POSE)
        for i in range(3):
            a.publish(a.prefix + f"master/lockdowns/a/{i}", b"L" * 40, MessageClass.CONTROL)
        assert await a.flush(10.0)
        assert await wait_until(lambda: len(got) == 6, 5.0)
        keys = [k.removeprefix(a.prefix) for k, _ in got]
        assert keys == [
            "robots/a/submaps/9/grid",
            "master/lockdowns/a/0",
            "master/lockdowns/a/1",
            "master/lockdowns/a/2",
            "robots/a/pose",
            "robots/a/submaps/0/grid",
        ]
        assert got[-1][1].startswith(b"r4")
        s = a.stats()["classes"]
        assert s["GRID"]["replaced"] == 4 and s["GRID"]["sent_messages"] == 2
        assert s["CONTROL"]["sent_messages"] == 3 and s["POSE"]["sent_messages"] == 1
        await close_all([a, b])

    run(main())


def test_long_run_rate_matches_the_budget_in_clock_time():
    async def main():
        clock = FastClock(scale=50.0)
        budget = 16_000.0
        (a,) = await start_fleet(["a"], clock=clock, budget_bps=budget, burst_bits=8000.0,
                                 hold_when_alone=False)
        t0 = clock.now()
        # 40 messages of ~2.5 kB (each bigger than the 1 kB bucket: sent whole, in debt).
        for i in range(40):
            a.publish(a.prefix + f"robots/a/submaps/{i}/grid", b"x" * 2500, MessageClass.GRID)
        assert await a.flush(30.0)
        elapsed = clock.now() - t0
        sent_bits = 8 * a.stats()["classes"]["GRID"]["sent_bytes"]
        # Never faster than budget (allowing the initial bucket); the sender is not lazy either.
        assert elapsed >= (sent_bits - 8000.0 - 8 * 2600) / budget
        assert elapsed <= 1.5 * sent_bits / budget + 2.0
        await a.close()

    run(main())


def test_shared_link_budget_charges_a_put_once_per_member():
    async def main():
        clock = FastClock(scale=50.0)
        budget = 16_000.0
        a, b, c = await start_fleet(["a", "b", "c"], clock=clock, budget_bps=budget,
                                    burst_bits=8000.0, shared_link=True)
        got = {"b": 0, "c": 0}
        for t in (b, c):
            t.subscribe(t.prefix + "**", lambda k, p, who=t.agent_id: got.__setitem__(
                who, got[who] + 1))
        for t in (b, c):
            await declarations_reached(a, t)
        t0 = clock.now()
        for i in range(20):
            a.publish(a.prefix + f"robots/a/submaps/{i}/grid", b"x" * 2500, MessageClass.GRID)
        assert await a.flush(30.0)
        elapsed = clock.now() - t0
        sent_bits = 8 * a.stats()["classes"]["GRID"]["sent_bytes"]
        # two members: each put crosses the shared link twice, and is paid for twice
        assert elapsed >= (2 * sent_bits - 8000.0 - 2 * 8 * 2600) / budget
        await wait_until(lambda: got == {"b": 20, "c": 20}, 10.0)
        await close_all([a, b, c])

    run(main())


def test_reserve_waits_its_turn_and_is_counted():
    async def main():
        clock = FastClock(scale=20.0)
        (a,) = await start_fleet(["a"], clock=clock, budget_bps=8000.0, burst_bits=8000.0,
                                 hold_when_alone=False)
        order = []
        a.publish(a.prefix + "g/0", b"x" * 900, MessageClass.GRID)  # drains the 1 kB bucket
        a.publish(a.prefix + "g/1", b"x" * 1000, MessageClass.GRID)
        r = asyncio.ensure_future(a.reserve(500, MessageClass.CONTROL))
        r.add_done_callback(lambda _: order.append(("reserve", a.stats()["classes"]["GRID"]
                                                    ["sent_messages"])))
        await r
        await a.flush(5.0)
        # The CONTROL reservation went before the second GRID message.
        assert order == [("reserve", 1)]
        assert a.stats()["reserved_bytes"] == 500
        await a.close()

    run(main())


def test_queryable_and_get():
    async def main():
        a, b, c = await start_fleet(["a", "b", "c"], budget_bps=None)

        def answerer(t):
            own = t.prefix + f"agents/{t.agent_id}/digest"

            async def answer(key, params):  # key is the query's (maybe a wildcard)
                n = int(params.get("n", "1"))
                return [(own, f"{own}:{i}".encode()) for i in range(n)]

            return answer

        async def failing(key, params):
            raise ValueError("no such thing")

        b.queryable(b.prefix + "agents/b/digest", answerer(b), cls=MessageClass.CONTROL)
        c.queryable(c.prefix + "agents/c/digest", answerer(c), cls=MessageClass.CONTROL)
        b.queryable(b.prefix + "agents/b/broken", failing)
        await declarations_reached(a, b)
        await declarations_reached(a, c)
        replies = await a.get(a.prefix + "agents/b/digest", 2.0, params={"n": "3"})
        k = a.prefix + "agents/b/digest"
        assert replies == [(k, f"{k}:{i}".encode()) for i in range(3)]
        everyone = await a.get(a.prefix + "agents/*/digest", 2.0)
        assert sorted(p for _, p in everyone) == sorted(
            f"{a.prefix}agents/{x}/digest:0".encode() for x in "bc"
        )
        assert await a.get(a.prefix + "agents/b/broken", 2.0) == []
        assert b.stats()["handler_errors"] == 1
        assert b.stats()["classes"]["CONTROL"]["reply_bytes"] > 0
        assert b.stats()["queries_answered"] == 2
        # replies counted by kind (one answer of 3 replies, one of 1), the queries by the asker
        assert b.stats()["by_kind"]["reply:agent_digest"]["messages"] == 4
        assert (b.stats()["by_kind"]["reply:agent_digest"]["bytes"]
                == b.stats()["classes"]["CONTROL"]["reply_bytes"])
        asked = a.stats()["by_kind"]
        assert asked["query:agent_digest"]["messages"] == 1
        assert asked["query:agents"]["messages"] == 2  # a wildcard and a key of no known kind
        assert await a.get(a.prefix + "agents/nobody/digest", 1.0) == []
        with pytest.raises(ValueError, match="outside this fleet"):
            await a.get("magicmap/otherfleet/agents/b/digest")
        await close_all([a, b, c])

    run(main())


def test_liveliness_join_and_leave():
    async def main():
        fleet = unique_fleet()
        (a,) = await start_fleet(["a"], fleet=fleet)
        events: list[tuple[str, bool]] = []
        a.on_membership(lambda agent, alive: events.append((agent, alive)))
        port = a.options.listen[0]
        b = Transport(
            TransportOptions(connect=[port], multicast_scouting=False),
            fleet=fleet, agent_id="b",
        )
        await b.start()
        assert await wait_until(lambda: ("b", True) in events)
        assert a.members() == {"b"}
        # b sees a too, and a late on_membership reports current members at once.
        late: list[tuple[str, bool]] = []
        assert await wait_until(lambda: b.members() == {"a"})
        b.on_membership(lambda agent, alive: late.append((agent, alive)))
        await asyncio.sleep(0)
        assert late == [("a", True)]
        await b.close()
        assert await wait_until(lambda: ("b", False) in events)
        assert a.members() == set()
        assert events == [("b", True), ("b", False)]
        await a.close()

    run(main())


def test_other_fleet_on_same_network_is_invisible():
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None)
        port = a.options.listen[0]
        other = Transport(TransportOptions(connect=[port], multicast_scouting=False),
                          fleet=unique_fleet(), agent_id="x")
        await other.start()
        got = []
        other.subscribe(other.prefix + "**", lambda k, p: got.append(k))
        a.publish(a.prefix + "robots/a/pose", b"p", MessageClass.POSE)
        await a.flush(2.0)
        await asyncio.sleep(0.3)
        assert got == [] and "x" not in a.members()
        await close_all([a, b, other])

    run(main())


def test_bad_input_is_refused_with_a_reason():
    with pytest.raises(ValueError, match="agent_id"):
        Transport(TransportOptions(), fleet="f", agent_id="a/b")
    with pytest.raises(ValueError, match="endpoint"):
        TransportOptions(listen=["not a locator"])
    with pytest.raises(ValueError):
        TransportOptions(budget_bps=-1)

    async def main():
        (a,) = await start_fleet(["a"])
        taken = Transport(TransportOptions(listen=a.options.listen, multicast_scouting=False),
                          fleet=a.fleet, agent_id="b")
        with pytest.raises(TransportError, match="cannot open the Zenoh session.*in use"):
            await taken.start()
        with pytest.raises(ValueError, match="query parameter"):
            await a.get(a.prefix + "agents/x/digest", 1.0, params={"prefix": "a;b"})
        with pytest.raises(TypeError, match="bytes"):
            a.publish(a.prefix + "x", "text", MessageClass.GRID)
        with pytest.raises(ValueError, match="outside"):
            a.publish("elsewhere/x", b"", MessageClass.GRID)
        await a.close()
        with pytest.raises(RuntimeError, match="closed"):
            a.publish(a.prefix + "x", b"", MessageClass.GRID)

    run(main())


def test_attachment_round_trip_and_foreign_attachments():
    from agent.transport.wire import encode_attachment

    att = decode_attachment(encode_attachment("r1", MessageClass.POSE, 7, {"r2", "gcs"}))
    assert att.sender == "r1" and att.cls is MessageClass.POSE and att.seq == 7
    assert att.excluded == {"r2", "gcs"}
    for junk in (None, b"", b"hello", b"m1;;0;1;", b"\xff\xfe", b"m1;a;9;1;"):
        assert decode_attachment(junk).sender == "?"


def test_query_replies_are_paid_from_the_answering_agents_budget():
    async def main():
        clock = FastClock(scale=20.0)
        # b answers under a tight budget: 8 kbit/s, 1 kB bucket.
        a, b = await start_fleet(["a", "b"], clock=clock, budget_bps=8000.0, burst_bits=8000.0)

        def answer(key):
            async def handler(_key, params):
                return [(key, bytes([i]) * 1000) for i in range(3)]
            return handler

        slow, free = b.prefix + "agents/b/digest", b.prefix + "agents/b/map"
        b.queryable(slow, answer(slow), budgeted=True)
        b.queryable(free, answer(free))
        await declarations_reached(a, b)
        t0 = clock.now()
        replies = await a.get(slow, 10.0)
        waited = clock.now() - t0
        assert [p[0] for _, p in replies] == [0, 1, 2]
        # ~3 kB at 8 kbit/s, less the full bucket at the start: at least ~2 s of clock time.
        assert waited >= (3 * 1000 * 8 - 8000) / 8000 * 0.9
        assert len(await a.get(free, 10.0)) == 3  # counted, not charged
        cls = b.stats()["classes"]["GRID"]
        assert cls["reply_bytes"] > 6000 and b.stats()["reserved_bytes"] == 0
        await close_all([a, b])

    run(main())


def test_a_reply_nobody_waits_for_is_dropped_unpaid_and_blocks_nothing():
    async def main():
        # real clock: the asker's wait is wall seconds. b: 8 kbit/s, 1 kB bucket; a 40 kB
        # answer would hold b's CONTROL line for ~40 s
        a, b = await start_fleet(["a", "b"], budget_bps=8000.0, burst_bits=8000.0)

        async def big(_key, params):
            return [(b.prefix + "agents/b/digest", b"x" * 40_000)]

        b.queryable(b.prefix + "agents/b/digest", big, cls=MessageClass.CONTROL, budgeted=True)
        got = []
        a.subscribe(a.prefix + "**", lambda k, p: got.append(k))
        await declarations_reached(a, b)
        await declarations_reached(b, a)
        assert await a.get(b.prefix + "agents/b/digest", 0.5) == []  # a gives up after 0.5 s
        await wait_until(lambda: b.stats()["replies_abandoned"] == 1, 5.0)
        assert b.stats()["sender"]["reservations"] == 0
        # what b publishes next goes at once, not after the abandoned answer's 40 s
        b.publish(b.prefix + "master/lockdowns/r1/0", b"l" * 100, MessageClass.CONTROL)
        await wait_until(lambda: got, 5.0)
        assert b.stats()["classes"]["CONTROL"]["reply_bytes"] == 0
        await close_all([a, b])

    run(main())


def test_alone_an_agent_holds_its_messages_until_a_peer_appears():
    async def main():
        fleet = unique_fleet()
        (a,) = await start_fleet(["a"], fleet=fleet, budget_bps=None)
        for rev in range(3):
            a.publish(a.prefix + "robots/a/submaps/0/grid", b"rev%d" % rev, MessageClass.GRID)
        a.publish(a.prefix + "robots/a/submaps/0/meta", b"meta", MessageClass.CONTROL)
        assert not await a.flush(0.3)  # nobody to send to: kept, newest revision only
        assert a.stats()["holding"] and a.stats()["classes"]["GRID"]["queued"] == 1
        b = Transport(TransportOptions(connect=a.options.listen, multicast_scouting=False),
                      fleet=fleet, agent_id="b")
        await b.start()
        got = []
        b.subscribe(b.prefix + "**", lambda k, p: got.append((k.rsplit("/", 1)[-1], p)))
        # a sends as soon as it sees b; b's subscription may still be on its way, so a put
        # may be missed (resync's job). Here: wait for declarations first, then a's flush.
        await declarations_reached(a, b)
        assert await a.flush(5.0)
        assert not a.stats()["holding"]
        await wait_until(lambda: len(got) == 2, 2.0)
        sent = a.stats()["classes"]
        assert sent["GRID"]["sent_messages"] == 1 and sent["GRID"]["replaced"] == 2
        assert sent["CONTROL"]["sent_messages"] == 1
        await close_all([a, b])

    run(main())


def test_a_burst_of_large_grids_is_not_dropped_by_zenoh():
    # Zenoh's default congestion control drops a put that finds its link queue full for 1 ms;
    # a burst (held messages flushing, a deep bucket) of big grids used to lose most of them.
    async def main():
        a, b = await start_fleet(["a", "b"], budget_bps=None)
        got = []
        b.subscribe(b.prefix + "**", lambda k, p: got.append(len(p)))
        await declarations_reached(a, b)
        for i in range(100):
            a.publish(a.prefix + f"robots/a/submaps/{i}/grid", b"g" * 60_000, MessageClass.GRID)
        assert await a.flush(10.0)
        assert await wait_until(lambda: len(got) == 100, 5.0), len(got)
        await close_all([a, b])

    run(main())
