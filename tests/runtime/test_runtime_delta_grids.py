"""Delta grids between real agents over a real transport: a revision following one that went
out travels as a delta, the receiver stores exactly the envelope the sender stored (so resync
serves full grids from every store), and a receiver without the base refuses the delta,
keeps lacking the item (its digest says so) and takes the full grid when resync brings it."""

from __future__ import annotations

import asyncio
import os

import numpy as np
import pytest

from agent.runtime.publish import OPEN_REVISION_HOLD_S
from agent.security.material import load_signer, new_fleet_material
from agent.slam.events import SubmapClosed, SubmapUpdated
from protocol import envelope, keys
from protocol.submap import UNKNOWN, Submap, SubmapId
from tests.support.runtime_helpers import Clock, agent_for
from tests.support.transport_helpers import close_all, start_fleet, unique_fleet, wait_until

pytestmark = pytest.mark.timeout(60)


def revision(seq: int, rev: int, stamp: float, seen: int, closed: bool = False,
             grow: int = 0) -> Submap:
    """Submap ``r1/seq``: ``seen`` rows free, a wall row, and ``grow`` columns added on the
    left (the origin moves), as the front-end's grids grow while mapping."""
    rng = np.random.default_rng(seq)
    occ = np.full((200, 150 + grow), UNKNOWN, np.uint8)
    occ[:seen, grow:] = rng.choice(np.array([0, 255], np.uint8), size=(seen, 150), p=[0.7, 0.3])
    return Submap(id=SubmapId("r1", seq), resolution=0.1, origin=(-0.1 * grow, 0.0),
                  occupancy=occ, vertical=np.zeros_like(occ), stamp=stamp, closed=closed,
                  revision=rev)


async def open_then_close(r1, tr1, gcs, clock, grid: str, close_after_s: float = 1.0,
                          grow: int = 4) -> Submap:
    """r1 publishes revision 1 of submap 0 (open, in full once the hold is over), then, after
    ``close_after_s``, the closed revision 2 (``grow`` columns wider); returns the closed one
    once ``gcs`` holds it."""
    await asyncio.sleep(0.5)  # subscriptions known on both sides
    clock.t = 5.0
    r1._produce(SubmapUpdated(revision(0, 1, 5.0, 100)))
    clock.t += OPEN_REVISION_HOLD_S + 0.1
    r1._release_held()  # still open after the hold: rev 1 goes out, in full
    assert await wait_until(lambda: gcs.store.get(grid) is not None)
    assert await tr1.flush(5.0)
    clock.t += close_after_s
    final = revision(0, 2, clock.t, 120, closed=True, grow=grow)
    r1._produce(SubmapClosed(final))
    assert await wait_until(lambda: gcs.store.get(grid).revision == 2)
    return final


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_revision_after_a_published_one_goes_as_a_delta_and_is_stored_in_full(tmp_path, signed):
    fleet = unique_fleet()
    material = None
    if signed:
        material = new_fleet_material(tmp_path / "keys", fleet,
                                      {"r1": "robot", "gcs": "gcs"}).root

    async def main():
        clock = Clock(0.0)
        tr1, tgcs = await start_fleet(["r1", "gcs"], clock=clock, budget_bps=None,
                                       fleet=fleet)
        assert tr1.fleet == fleet
        r1 = agent_for("r1", fleet, tmp_path, tr1, clock, material)
        gcs = agent_for("gcs", fleet, tmp_path, tgcs, clock, material)
        live: list[bytes] = []

        def on(key, payload):
            if keys.parse(key).kind is keys.Kind.SUBMAP_GRID:
                live.append(payload)
            gcs._on_sample(key, payload)

        tgcs.subscribe(keys.fleet_all(fleet), on)
        grid = keys.submap_grid(fleet, "r1", 0)
        try:
            final = await open_then_close(r1, tr1, gcs, clock, grid)

            assert r1.deltas["sent"] == 1 and r1.deltas["resolved"] == 0
            assert r1.deltas["bytes"] < 0.7 * r1.deltas["full_bytes"]
            assert gcs.deltas["resolved"] == 1 and not gcs.rejects
            assert envelope.decode(live[-1]).body.is_delta
            # the receiver holds, byte for byte, the (signed) full envelope the sender stored
            assert gcs.store.get(grid).payload == r1.store.get(grid).payload
            held = gcs.graph.submaps[SubmapId("r1", 0)]
            np.testing.assert_array_equal(held.occupancy, final.occupancy)
            assert r1.stats()["delta_grids"]["sent"] == 1
        finally:
            r1.store.close()
            gcs.store.close()
            await close_all([tr1, tgcs])

    asyncio.run(main())


def test_with_delta_grids_off_every_revision_goes_in_full(tmp_path):
    """``budget.delta_grids = false`` (a fleet with agents from before delta grids)."""

    async def main():
        clock = Clock(0.0)
        tr1, tgcs = await start_fleet(["r1", "gcs"], clock=clock, budget_bps=None)
        fleet = tr1.fleet
        r1 = agent_for("r1", fleet, tmp_path, tr1, clock, budget={"delta_grids": False})
        gcs = agent_for("gcs", fleet, tmp_path, tgcs, clock)
        live: list[bytes] = []

        def on(key, payload):
            if keys.parse(key).kind is keys.Kind.SUBMAP_GRID:
                live.append(payload)
            gcs._on_sample(key, payload)

        tgcs.subscribe(keys.fleet_all(fleet), on)
        grid = keys.submap_grid(fleet, "r1", 0)
        try:
            await open_then_close(r1, tr1, gcs, clock, grid)
            assert r1.deltas["sent"] == 0 and len(live) == 2
            assert not any(envelope.decode(p).body.is_delta for p in live)
            assert gcs.store.get(grid).payload == r1.store.get(grid).payload
        finally:
            r1.store.close()
            gcs.store.close()
            await close_all([tr1, tgcs])

    asyncio.run(main())


def test_receiver_without_the_base_refuses_and_resync_brings_the_full_grid(tmp_path):
    async def main():
        clock = Clock(0.0)
        tr1, tgcs, tr2 = await start_fleet(["r1", "gcs", "r2"], clock=clock, budget_bps=None)
        fleet = tr1.fleet
        r1 = agent_for("r1", fleet, tmp_path, tr1, clock)
        gcs = agent_for("gcs", fleet, tmp_path, tgcs, clock)
        late = agent_for("r2", fleet, tmp_path, tr2, clock)  # missed the open revision
        grid = keys.submap_grid(fleet, "r1", 0)
        live: list[tuple[str, bytes]] = []
        tgcs.subscribe(keys.fleet_all(fleet), lambda k, p: (gcs._on_sample(k, p),
                                                            live.append((k, p))))
        try:
            await open_then_close(r1, tr1, gcs, clock, grid, close_after_s=0.0, grow=0)
            delta_key, delta = next((k, p) for k, p in reversed(live) if k == grid)
            assert envelope.decode(delta).body.is_delta

            late._on_sample(delta_key, delta)  # what r2 would have got live
            assert late.deltas["no_base"] == 1 and not late.rejects  # nothing wrong with it
            assert late.store.get(grid) is None  # not marked held: its digest lacks it
            assert SubmapId("r1", 0) not in late.graph.submaps
            late._on_resynced(grid, r1.store.get(grid).payload)  # resync's fetch: full
            assert late.store.get(grid).payload == gcs.store.get(grid).payload
            assert late.graph.submaps[SubmapId("r1", 0)].revision == 2
        finally:
            for a in (r1, gcs, late):
                a.store.close()
            await close_all([tr1, tgcs, tr2])

    asyncio.run(main())


def test_no_delta_while_a_grid_is_still_queued_or_nobody_is_reachable(tmp_path):
    async def main():
        clock = Clock(0.0)
        (tr1,) = await start_fleet(["r1"], clock=clock, budget_bps=None)
        r1 = agent_for("r1", tr1.fleet, tmp_path, tr1, clock)
        try:
            clock.t = 5.0
            r1._produce(SubmapUpdated(revision(0, 1, 5.0, 100)))
            clock.t += OPEN_REVISION_HOLD_S + 0.1
            r1._release_held()
            r1._produce(SubmapClosed(revision(0, 2, clock.t, 120, closed=True)))
            assert tr1.holding  # alone: the base never left, so the close goes in full
            assert r1.deltas["sent"] == 0 and r1.deltas["full"] == {"holding": 1}
        finally:
            r1.store.close()
            await close_all([tr1])

    asyncio.run(main())


def test_a_peer_that_joined_after_the_base_gets_the_full_grid(tmp_path):
    from agent.transport import Transport, TransportOptions
    from tests.support.transport_helpers import free_port

    async def main():
        clock = Clock(0.0)
        tr1, tgcs = await start_fleet(["r1", "gcs"], clock=clock, budget_bps=None)
        r1 = agent_for("r1", tr1.fleet, tmp_path, tr1, clock)
        late = None
        try:
            clock.t = 5.0
            r1._produce(SubmapUpdated(revision(0, 1, 5.0, 100)))
            clock.t += OPEN_REVISION_HOLD_S + 0.1
            r1._release_held()  # the base goes out while only the gcs can hear it
            assert await tr1.flush(5.0)
            r1_port = tr1.options.listen[0]
            late = Transport(TransportOptions(listen=[f"tcp/127.0.0.1:{free_port()}"],
                                              connect=[r1_port], multicast_scouting=False),
                             fleet=tr1.fleet, agent_id="r2", clock=clock)
            await late.start()
            assert await wait_until(lambda: "r2" in tr1.members(), 10.0)
            r1._produce(SubmapClosed(revision(0, 2, clock.t, 120, closed=True)))
            assert r1.deltas["sent"] == 0 and r1.deltas["full"] == {"joined": 1}
        finally:
            r1.store.close()
            await close_all([t for t in (tr1, tgcs, late) if t is not None])

    asyncio.run(main())


def test_a_delta_whose_rebuilt_grid_does_not_verify_is_a_reject(tmp_path):
    from protocol.grid_delta import make_delta
    from protocol.messages import GridBase, SubmapGrid

    m = new_fleet_material(tmp_path / "keys", "f1", {"r1": "robot", "gcs": "gcs"})
    gcs = agent_for("gcs", "f1", tmp_path, None, Clock(0.0), m.root)
    r1 = load_signer(m.signing_key("r1"), "r1")
    try:
        base, final = revision(0, 1, 5.0, 100), revision(0, 2, 9.0, 120, closed=True)
        gk = keys.submap_grid("f1", "r1", 0)
        gcs._on_sample(gk, envelope.encode(SubmapGrid.from_submap(base, level=15), "r1", 1,
                                           5.0, signer=r1))
        assert gcs.store.get(gk).revision == 1
        delta = make_delta(SubmapGrid.from_submap(final, level=15), base, 15)
        # signed by a fleet member, but the tag it carries is not the full grid's
        wrong = GridBase(**{**delta.base.model_dump(), "tag": os.urandom(64)})
        forged = SubmapGrid(**{**delta.model_dump(exclude={"base"}), "base": wrong})
        gcs._on_sample(gk, envelope.encode(forged, "r1", 2, 9.0, signer=r1))
        assert gcs.rejects["delta-rebuild"] == 1
        assert gcs.store.get(gk).revision == 1  # still lacking revision 2: resync fetches it
    finally:
        gcs.store.close()
