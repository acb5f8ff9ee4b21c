"""Catch-up after an outage starts at once, not at the next periodic resync round.

Three agents (real transports over loopback Zenoh, real stores, the real resync) on a simulated
clock; periodic rounds are effectively off (``period_s`` = 10^6 s), so anything a test sees
arriving after the outage came from the event-driven path: membership seeing the agent back
(a link-down window), or an agent heard from again after a silence that membership never saw
(a total loss window: links and liveliness stay up, every message is lost). A catch-up that
waited for a periodic round would never finish here, and the test would fail.

Time bounds are in clock seconds and generous (the clock runs at 2x, so a loaded 2-core machine
that stalls the processes for a few wall seconds still passes); the speed of catch-up is
measured by ``magicmap bench demo``, not here.
"""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from agent.store import Store
from agent.transport import MessageClass
from agent.transport.faults import parse_fault_plan
from agent.transport.resync import Resync, ResyncOptions, is_item
from protocol import envelope, keys
from protocol.examples import example_submap
from protocol.messages import RobotPose, SubmapGrid, SubmapMeta
from protocol.submap import SubmapId
from tests.support.transport_helpers import (
    FastClock,
    close_all,
    declarations_reached,
    start_fleet,
    wait_until,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]

SCALE = 2.0
BOUND_S = 40.0
"""Clock seconds after the outage within which every agent must hold every item: ~20 s wall,
far more than the few seconds it takes; a periodic round would come after 10^6 s."""


class Agent:
    """A transport, a store, a receive path that stores what arrives, and resync."""

    def __init__(self, transport, store: Store, clock, opts: ResyncOptions) -> None:
        self.t = transport
        self.id = transport.agent_id
        self.fleet = transport.fleet
        self.store = store
        self.resync = Resync(transport, store, self.fleet, self.id, clock, on_item=self.receive,
                             options=opts)
        self.clock = clock
        self.seq = 0

    def receive(self, key: str, payload: bytes) -> None:
        env = envelope.decode(payload, key_expr=key)
        if is_item(key):
            self.store.put(key, env.revision, payload)

    def produce(self, seqs: range) -> None:
        """Persist, then publish, each submap's meta and grid (the runtime's order)."""
        base = example_submap()
        for seq in seqs:
            sm = dataclasses.replace(base, id=SubmapId(self.id, seq), revision=2, closed=True)
            for key, body, cls in (
                (keys.submap_meta(self.fleet, self.id, seq),
                 SubmapMeta.from_submap(sm, opened=float(seq)), MessageClass.CONTROL),
                (keys.submap_grid(self.fleet, self.id, seq), SubmapGrid.from_submap(sm),
                 MessageClass.GRID),
            ):
                data = envelope.encode(body, sender=self.id, seq=self.store.next_seq(self.id),
                                       stamp=self.clock.now())
                self.store.put(key, body.revision_hint or 2, data)
                self.t.publish(key, data, cls)

    async def heartbeat(self) -> None:
        """A robot's pose once per clock second: what makes an agent heard."""
        while True:
            body = RobotPose(robot=self.id, submap_seq=0, pose=(0.0, 0.0, 0.0),
                             stamp=self.clock.now())
            data = envelope.encode(body, sender=self.id, seq=self.store.next_seq(self.id),
                                   stamp=self.clock.now())
            self.t.publish(keys.robot_pose(self.fleet, self.id), data, MessageClass.POSE)
            await asyncio.sleep(1.0 / SCALE)

    def items(self) -> dict[str, int]:
        return {k: v for k, v in self.store.revisions(keys.fleet_prefix(self.fleet)).items()
                if is_item(k)}


async def fleet_with(tmp_path, plan, **transport) -> tuple[list[Agent], FastClock, list]:
    clock = FastClock(scale=SCALE)
    ts = await start_fleet(["a", "b", "c"], clock=clock, faults=plan, budget_bps=200_000.0,
                           **transport)
    opts = ResyncOptions(period_s=1e6, serve_digest=True, batch=4)
    agents = [Agent(t, Store(tmp_path / f"{t.agent_id}.sqlite"), clock, opts) for t in ts]
    for ag in agents:
        ag.t.subscribe(keys.fleet_all(ag.fleet), ag.receive)
        await ag.resync.start()
    for x in agents:
        for y in agents:
            if x is not y:
                await declarations_reached(x.t, y.t)
    beats = [asyncio.ensure_future(ag.heartbeat()) for ag in agents]
    return agents, clock, beats


async def shut(agents: list[Agent], beats: list) -> None:
    for b in beats:
        b.cancel()
    for ag in agents:
        await ag.resync.close()
    await close_all([ag.t for ag in agents])
    for ag in agents:
        ag.store.close()


async def wait_clock(clock: FastClock, t: float) -> None:
    while clock.now() < t:
        await asyncio.sleep(0.02)


def in_step(agents: list[Agent], n: int) -> bool:
    held = [ag.items() for ag in agents]
    return all(len(h) == n for h in held) and all(h == held[0] for h in held)


async def outage_and_return(agents, clock, start_s: float, end_s: float) -> float:
    """a and c map on while b is away, b maps alone; returns the clock seconds from the end of
    the outage until all three hold the same 2 x 15 submaps' items (or fails)."""
    a, b, c = agents
    a.produce(range(0, 2))
    assert await wait_until(lambda: in_step(agents, 4), 10.0)
    await wait_clock(clock, start_s + 1.0)
    a.produce(range(2, 8))  # 6 submaps b misses (> 1 batch: striped over a and c)
    c.produce(range(0, 3))
    b.produce(range(0, 4))  # made alone
    await wait_until(lambda: len(c.items()) == 2 * (8 + 3), 10.0)
    await wait_clock(clock, end_s)
    ok = await wait_until(lambda: in_step(agents, 2 * (8 + 3 + 4)),
                          BOUND_S / SCALE + (end_s - clock.now()) / SCALE)
    took = clock.now() - end_s
    assert ok, ({ag.id: len(ag.items()) for ag in agents}, f"{took:.1f} clock s")
    return took


def test_catch_up_after_a_link_down_window_starts_at_once(tmp_path) -> None:
    async def main():
        plan = parse_fault_plan({"link_down": [{"agent": "b", "start_s": 6.0, "end_s": 16.0}]})
        agents, clock, beats = await fleet_with(tmp_path, plan)
        try:
            await outage_and_return(agents, clock, 6.0, 16.0)
            a, b, c = agents
            # b's catch-up of a's outage submaps was spread over a and c (both hold them)
            assert b.resync.stats.per_peer.get("a", 0) > 0
            assert b.resync.stats.per_peer.get("c", 0) > 0
            assert b.resync.stats.failed == 0
        finally:
            await shut(agents, beats)

    asyncio.run(main())


def test_catch_up_after_a_silent_outage_starts_when_the_agent_is_heard_again(tmp_path) -> None:
    """Every message to and from b is lost for 10 clock s, but its links and liveliness stay up
    (an outage shorter than the Zenoh lease): membership never changes, and only hearing b
    again (and b hearing the others) can start the catch-up."""

    async def main():
        plan = parse_fault_plan({"drop": [{"fraction": 1.0, "agents": ["b"], "start_s": 6.0,
                                           "end_s": 16.0}]})
        agents, clock, beats = await fleet_with(tmp_path, plan, rejoin_gap_s=5.0)
        try:
            a, b, c = agents
            joins = {ag.id: [] for ag in agents}
            for ag in agents:
                ag.t.on_membership(lambda who, alive, me=ag.id: joins[me].append((who, alive)))
            await asyncio.sleep(0.1)
            for ag in agents:
                joins[ag.id].clear()
            await outage_and_return(agents, clock, 6.0, 16.0)
            assert b.t.members() == {"a", "c"}  # never left, as far as membership knew
            assert all(alive for js in joins.values() for _, alive in js)
            assert ("b", True) in joins["a"] and ("a", True) in joins["b"]
            # b heard nobody for the gap, so it was b that was cut off: every member is back at
            # once for b (told of only the first one heard, its resync would skip the buckets
            # of the others, expecting rounds with them that never came)
            assert ("c", True) in joins["b"] and ("b", True) in joins["c"]
            # (a's report of b may come from hearing b again or, on a loaded machine, from a
            # lease expiry and return; b's can only come from hearing the others again)
            assert b.t.reheard >= 1
        finally:
            await shut(agents, beats)

    asyncio.run(main())
