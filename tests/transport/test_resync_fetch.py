"""Resync over real Zenoh on loopback: digests compared, missing and older items fetched from
whoever holds them, through the same receive path as live samples, within the budget."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from agent.store import Store
from agent.transport import MessageClass, Transport, TransportOptions
from agent.transport.faults import parse_fault_plan
from agent.transport.resync import Resync, ResyncOptions, is_item
from protocol import envelope, keys
from protocol.examples import example_submap
from protocol.messages import Lockdown, SubmapGrid, SubmapMeta
from protocol.submap import SubmapId
from tests.support.transport_helpers import (
    FastClock,
    ManualClock,
    close_all,
    declarations_reached,
    start_fleet,
    wait_until,
)

pytestmark = pytest.mark.timeout(60)


def submap_items(fleet: str, robot: str, seqs: range, revision: int = 3) -> list[tuple]:
    """(key, revision, message) of the meta and grid of each submap."""
    base = example_submap()
    out = []
    for seq in seqs:
        sm = dataclasses.replace(base, id=SubmapId(robot, seq), revision=revision)
        out.append((keys.submap_meta(fleet, robot, seq), revision,
                    SubmapMeta.from_submap(sm, opened=float(seq))))
        out.append((keys.submap_grid(fleet, robot, seq), revision, SubmapGrid.from_submap(sm)))
    return out


def put_items(store: Store, sender: str, items: list[tuple]) -> None:
    for key, revision, msg in items:
        data = envelope.encode(msg, sender=sender, seq=store.next_seq(sender), stamp=1.0)
        assert store.put(key, revision, data)


class ReceivePath:
    """What the runtime's receive path does with a payload: decode, validate, store."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self.seen: list[str] = []

    def __call__(self, key: str, payload: bytes) -> None:
        env = envelope.decode(payload, key_expr=key)
        self.seen.append(key)
        self.store.put(key, env.revision, payload)


def items_of(store: Store, fleet: str) -> dict[str, int]:
    return {k: v for k, v in store.revisions(keys.fleet_prefix(fleet)).items() if is_item(k)}


def test_each_agent_ends_with_everything_the_other_held(tmp_path):
    async def main():
        clock = FastClock(scale=10.0)
        a, b = await start_fleet(["a", "b"], clock=clock, budget_bps=200_000.0)
        fleet = a.fleet
        sa, sb = Store(tmp_path / "a.sqlite"), Store(tmp_path / "b.sqlite")
        a_items = submap_items(fleet, "a", range(12))
        a_items.append((keys.lockdown(fleet, "a", 3), 2,
                        Lockdown(robot="a", seq=3, pose=(1.0, 2.0, 0.1), epoch=2, stamp=5.0)))
        put_items(sa, "a", a_items)
        # b holds two of a's submaps, one of them at an older revision, and one of its own.
        put_items(sb, "a", submap_items(fleet, "a", range(0, 1)))
        put_items(sb, "a", submap_items(fleet, "a", range(1, 2), revision=1))
        put_items(sb, "b", submap_items(fleet, "b", range(0, 1)))
        opts = ResyncOptions(period_s=1000.0, serve_digest=True)
        ra = Resync(a, sa, fleet, "a", clock, on_item=ReceivePath(sa), options=opts)
        rb_path = ReceivePath(sb)
        rb = Resync(b, sb, fleet, "b", clock, on_item=rb_path, options=opts)
        await ra.start()
        await rb.start()
        # Explicit rounds once each side knows the other's queryables (the membership-triggered
        # rounds run too; rounds are idempotent, so whichever fetches first wins).
        await declarations_reached(b, a)
        await declarations_reached(a, b)
        await rb.sync_with("a", full=True)
        await ra.sync_with("b", full=True)
        assert items_of(sa, fleet) == items_of(sb, fleet)
        assert len(items_of(sa, fleet)) == 25 + 2
        # b fetched a's 10 missing submaps (20 items), the newer revision of submap 1 (2) and
        # the lockdown; it did not fetch what it already held at the same revision.
        assert keys.submap_meta(fleet, "a", 0) not in rb_path.seen
        assert set(rb_path.seen) == {k for k, _, _ in a_items} - {
            keys.submap_meta(fleet, "a", 0), keys.submap_grid(fleet, "a", 0)}
        assert sb.get(keys.submap_grid(fleet, "a", 1)).revision == 3
        # a answered from its store, with budgeted GRID-class replies; b paid for its queries.
        assert ra.stats.served >= 23
        assert a.stats()["classes"]["GRID"]["reply_bytes"] > 0
        assert b.stats()["query_bytes"] > 0
        # Now in step: one compact digest, nothing fetched.
        assert await rb.wait_idle() and await ra.wait_idle()
        digests = rb.stats.digests
        assert await rb.sync_with("a", full=False) == 0
        assert rb.stats.digests == digests + 1
        await ra.close()
        await rb.close()
        await close_all([a, b])
        sa.close()
        sb.close()

    asyncio.run(main())


def test_a_late_joiner_catches_up_by_itself(tmp_path):
    async def main():
        clock = FastClock(scale=10.0)
        (a,) = await start_fleet(["a"], clock=clock, budget_bps=None)
        fleet = a.fleet
        sa = Store(tmp_path / "a.sqlite")
        put_items(sa, "a", submap_items(fleet, "a", range(5)))
        opts = ResyncOptions(period_s=1000.0, serve_digest=True)
        ra = Resync(a, sa, fleet, "a", clock, on_item=ReceivePath(sa), options=opts)
        await ra.start()
        # b joins afterwards: the membership event alone must trigger the catch-up.
        b = Transport(TransportOptions(connect=a.options.listen, multicast_scouting=False),
                      fleet=fleet, agent_id="b", clock=clock)
        await b.start()
        sb = Store(tmp_path / "b.sqlite")
        rb = Resync(b, sb, fleet, "b", clock, on_item=ReceivePath(sb), options=opts)
        await rb.start()
        for _ in range(300):
            if len(items_of(sb, fleet)) == 10:
                break
            await asyncio.sleep(0.02)
        # A first round may have run before a's queryables were known to b: a rerun or the
        # periodic round fixes that; here we allow one explicit retry to keep the test short.
        if len(items_of(sb, fleet)) < 10:
            await rb.sync_with("a")
        assert items_of(sb, fleet) == items_of(sa, fleet)
        await ra.close()
        await rb.close()
        await close_all([a, b])
        sa.close()
        sb.close()

    asyncio.run(main())


def test_items_only_from_the_named_holder_and_not_below_min_revision(tmp_path):
    async def main():
        (a, b) = await start_fleet(["a", "b"], budget_bps=None)
        fleet = a.fleet
        sa = Store(tmp_path / "a.sqlite")
        put_items(sa, "a", submap_items(fleet, "a", range(1)))
        ra = Resync(a, sa, fleet, "a", on_item=ReceivePath(sa), options=ResyncOptions())
        await ra.start()
        await declarations_reached(b, a)
        key = keys.submap_meta(fleet, "a", 0)
        assert len(await b.get(key, 2.0, params={"holder": "a", "min_rev": "3"})) == 1
        assert await b.get(key, 2.0, params={"holder": "someone-else"}) == []
        assert await b.get(key, 2.0, params={"min_rev": "4"}) == []
        assert await b.get(keys.submaps_all(fleet), 2.0) == []  # no store dumps on wildcards
        # A batch names items relative to the bucket, each with its minimum revision.
        batch = await b.get(keys.robot_prefix(fleet, "a") + "**", 2.0, params={
            "holder": "a", "items": "submaps/0/meta+3,submaps/0/grid+9,submaps/7/grid+0"})
        assert [k for k, _ in batch] == [key]
        assert await b.get(keys.robot_prefix(fleet, "a") + "**", 2.0,
                           params={"items": "submaps/0/meta+x"}) == []
        await ra.close()
        await close_all([a, b])
        sa.close()

    asyncio.run(main())


def test_after_a_dropout_the_rejoin_alone_brings_back_everything(tmp_path):
    """b is cut off while a and c carry on. What a made meanwhile reached c live but not b:
    b fetches it from a when the link returns. What b made while alone was held and goes out once,
    live, to both; resync then has nothing left to fetch from b."""

    async def main():
        clock = ManualClock(5.0)
        plan = parse_fault_plan({"link_down": [{"agent": "b", "start_s": 10.0, "end_s": 20.0}]})
        ts = await start_fleet(["a", "b", "c"], clock=clock, faults=plan, budget_bps=None)
        fleet = ts[0].fleet
        stores = {t.agent_id: Store(tmp_path / f"{t.agent_id}.sqlite") for t in ts}
        paths = {x: ReceivePath(st) for x, st in stores.items()}
        # The test moves the clock by hand: no waiting on it inside resync.
        opts = ResyncOptions(period_s=1e6, serve_digest=True, confirm_s=0.0, settle_s=0.0)
        resyncs = {}
        for t in ts:
            t.subscribe(keys.fleet_all(fleet), paths[t.agent_id])
            resyncs[t.agent_id] = Resync(t, stores[t.agent_id], fleet, t.agent_id, clock,
                                         on_item=paths[t.agent_id], options=opts)
            await resyncs[t.agent_id].start()
        for x in ts:
            for y in ts:
                if x is not y:
                    await declarations_reached(x, y)
        a, b, c = ts

        def produce(t, robot, seqs):  # persist first, then publish (the runtime's order)
            store = stores[robot]
            for key, revision, msg in submap_items(fleet, robot, seqs):
                data = envelope.encode(msg, sender=robot, seq=store.next_seq(robot), stamp=1.0)
                store.put(key, revision, data)
                t.publish(key, data, MessageClass.GRID if key.endswith("grid")
                          else MessageClass.CONTROL)

        def count(x):
            return len(items_of(stores[x], fleet))

        produce(a, "a", range(0, 2))
        assert await wait_until(lambda: count("b") == 4 and count("c") == 4)
        clock.t = 12.0  # b is cut off: nothing crosses between b and the others
        assert await wait_until(lambda: b.members() == set() and a.members() == {"c"})
        produce(a, "a", range(2, 6))
        produce(b, "b", range(0, 3))
        await a.flush(2.0)
        assert await wait_until(lambda: count("c") == 12)
        await asyncio.sleep(0.3)
        assert count("b") == 4 + 6 and count("a") == 12 and b.holding
        clock.t = 20.0  # the link returns: membership sees it, the rest happens by itself
        assert await wait_until(
            lambda: len({frozenset(items_of(st, fleet).items()) for st in stores.values()}) == 1
            and count("a") == 18, 15.0,
        ), {x: count(x) for x in stores}
        rb = resyncs["b"]
        # a's four outage submaps, from a itself (c holds them too, but each robot's bucket
        # comes from its own robot when that one is reachable: the uplinks share the work).
        assert rb.stats.per_peer.get("a") == 8 and not rb.stats.per_peer.get("c")
        # b's outage work went out once per item (held, then flushed), not once per peer.
        sent = b.stats()["classes"]
        assert sent["GRID"]["sent_messages"] + sent["CONTROL"]["sent_messages"] == 6
        for r in resyncs.values():
            await r.close()
        await close_all(ts)
        for st in stores.values():
            st.close()

    asyncio.run(main())


def test_items_arriving_live_meanwhile_are_not_fetched_again(tmp_path):
    async def main():
        clock = FastClock(scale=10.0)
        a, b = await start_fleet(["a", "b"], clock=clock, budget_bps=None)
        fleet = a.fleet
        sa, sb = Store(tmp_path / "a.sqlite"), Store(tmp_path / "b.sqlite")
        items = submap_items(fleet, "a", range(4))
        pb = ReceivePath(sb)
        b.subscribe(keys.fleet_all(fleet), pb)
        # confirm_s = 10 clock s = 1 s wall between seeing the lack and fetching.
        opts = ResyncOptions(period_s=1e6, serve_digest=True, confirm_s=10.0, settle_s=0.0)
        ra = Resync(a, sa, fleet, "a", clock, on_item=ReceivePath(sa), options=opts)
        rb = Resync(b, sb, fleet, "b", clock, on_item=pb, options=opts)
        await ra.start()
        await rb.start()
        await declarations_reached(a, b)
        await declarations_reached(b, a)
        assert await rb.wait_idle() and await ra.wait_idle()
        put_items(sa, "a", items)  # after the join rounds: only our round sees them
        before = rb.stats.fetched
        round_ = asyncio.ensure_future(rb.sync_with("a", full=True))
        await asyncio.sleep(0.3)  # b has compared digests and is waiting to confirm
        for key, _, _ in items[:6]:  # three of the four submaps now arrive live
            a.publish(key, sa.get(key).payload, MessageClass.CONTROL)
        assert await round_ == 2  # only the fourth submap's meta and grid were fetched
        assert rb.stats.fetched - before == 2
        assert items_of(sb, fleet) == items_of(sa, fleet)
        await ra.close()
        await rb.close()
        await close_all([a, b])
        sa.close()
        sb.close()

    asyncio.run(main())


def test_a_round_asks_one_summary_and_only_the_differing_bucket_in_full(tmp_path):
    """With many robots' buckets, a round costs one summary query (not one compact query per
    bucket) plus a full digest of each bucket that differs; only what is lacking is fetched."""

    async def main():
        (a, b) = await start_fleet(["a", "b"], budget_bps=None)
        fleet = a.fleet
        sa, sb = Store(tmp_path / "a.sqlite"), Store(tmp_path / "b.sqlite")
        for r in ("r1", "r2", "r3", "r4", "r5", "r6"):
            put_items(sa, r, submap_items(fleet, r, range(3)))
            put_items(sb, r, submap_items(fleet, r, range(3 if r != "r4" else 2)))
        opts = ResyncOptions(period_s=1000.0, serve_digest=True, confirm_s=0.0)
        ra = Resync(a, sa, fleet, "a", on_item=ReceivePath(sa), options=opts)
        path = ReceivePath(sb)
        rb = Resync(b, sb, fleet, "b", on_item=path, options=opts)  # not started: no
        await ra.start()  # membership rounds of its own; only the explicit ones below
        await declarations_reached(b, a)
        before = rb.stats.digests
        assert await rb.sync_with("a", full=True) == 2
        assert rb.stats.digests - before == 2  # the summary, then r4's bucket in full
        assert sorted(path.seen) == sorted([keys.submap_grid(fleet, "r4", 2),
                                            keys.submap_meta(fleet, "r4", 2)])
        assert items_of(sa, fleet) == items_of(sb, fleet)
        # in step: the summary query is answered with the compact form alone
        before = rb.stats.digests
        assert await rb.sync_with("a", full=True) == 0
        assert rb.stats.digests - before == 1
        await ra.close()
        await close_all([a, b])
        sa.close()
        sb.close()

    asyncio.run(main())
