"""What a robot sends for its submaps: open revisions held until a close supersedes them, the
final revision once, unchanged revisions not at all - over a real transport to a real peer."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from agent.runtime.publish import MIN_CHANGED_CELLS, OPEN_REVISION_HOLD_S
from agent.slam.events import SubmapClosed, SubmapUpdated
from protocol import envelope, keys
from protocol.submap import UNKNOWN, Submap, SubmapId
from tests.support.runtime_helpers import Clock, agent_for
from tests.support.transport_helpers import close_all, declarations_reached, start_fleet, wait_until

pytestmark = pytest.mark.timeout(60)


def revision(seq: int, rev: int, stamp: float, seen: int, closed: bool = False) -> Submap:
    """Submap ``r1/seq`` with ``seen`` rows of free cells (more rows, more cells changed)."""
    occ = np.full((60, 50), UNKNOWN, np.uint8)
    occ[:seen] = 0
    return Submap(id=SubmapId("r1", seq), resolution=0.1, origin=(0.0, 0.0), occupancy=occ,
                  vertical=np.zeros_like(occ), stamp=stamp, closed=closed, revision=rev)


def test_open_revisions_are_held_superseded_or_released(tmp_path):
    async def main():
        clock = Clock(0.0)
        r1, peer = await start_fleet(["r1", "gcs"], clock=clock, budget_bps=None)
        fleet = r1.fleet
        got: list[tuple[str, int, bool]] = []

        def on(key, payload):
            if keys.parse(key).kind is keys.Kind.SUBMAP_GRID:
                body = envelope.decode(payload).body
                got.append((key, body.revision, body.closed))

        peer.subscribe(keys.fleet_all(fleet), on)
        await declarations_reached(r1, peer)
        agent = agent_for("r1", fleet, tmp_path, r1, clock)
        grid0 = keys.submap_grid(fleet, "r1", 0)
        try:
            # submap 0: an open revision, closed within the hold: only the closed one goes out
            clock.t = 5.0
            agent._produce(SubmapUpdated(revision(0, 1, 5.0, 10)))
            assert agent.store.get(grid0).revision == 1  # stored at once: resync can serve it
            clock.t = 5.0 + OPEN_REVISION_HOLD_S / 2
            agent._release_held()
            final = revision(0, 2, clock.t, 20, closed=True)
            agent._produce(SubmapUpdated(final))  # the front-end's pair: published once
            agent._produce(SubmapClosed(final))
            assert await wait_until(lambda: len(got) == 1)
            assert got == [(grid0, 2, True)]
            assert agent.publishing.open_revisions_superseded == 1
            assert agent.emitted["grid_closed"][0] == 1 and "grid_open" not in agent.emitted

            # submap 1: an open revision still open when the hold ends goes out then
            grid1 = keys.submap_grid(fleet, "r1", 1)
            agent._produce(SubmapUpdated(revision(1, 1, clock.t, 10)))
            clock.t += OPEN_REVISION_HOLD_S / 2
            agent._release_held()
            await asyncio.sleep(0.3)
            assert len(got) == 1  # not yet
            clock.t += OPEN_REVISION_HOLD_S
            agent._release_held()
            assert await wait_until(lambda: len(got) == 2)
            assert got[1] == (grid1, 1, False)
            assert agent.publishing.open_revisions_published == 1

            # a revision changing fewer than MIN_CHANGED_CELLS cells is not produced at all
            rows = max(1, (MIN_CHANGED_CELLS - 1) // 50)  # 50 cells a row
            agent._produce(SubmapUpdated(revision(1, 2, clock.t, 10 + rows)))
            assert agent.publishing.open_revisions_unchanged == 1
            assert agent.store.get(grid1).revision == 1
            agent._produce(SubmapUpdated(revision(1, 3, clock.t, 10 + rows + 10)))
            assert agent.store.get(grid1).revision == 3  # 10 more rows: 500 cells, produced
        finally:
            agent.store.close()
            await close_all([r1, peer])

    asyncio.run(main())


def test_a_still_robot_sends_its_pose_as_a_heartbeat_only(tmp_path):
    from agent.runtime.publish import POSE_HEARTBEAT_S, POSE_MIN_MOVE_M

    async def main():
        clock = Clock(0.0)
        (r1,) = await start_fleet(["r1"], clock=clock, budget_bps=None)
        agent = agent_for("r1", r1.fleet, tmp_path, r1, clock)
        sid = SubmapId("r1", 0)
        try:
            for i in range(12):  # parked for 12 s at the 1 Hz pose rate
                clock.t = float(i)
                agent._publish_pose(sid, np.array([1.0, 2.0, 0.3]))
            assert agent.emitted["RobotPose"][0] == 1 + int(11 // POSE_HEARTBEAT_S)
            sent = agent.emitted["RobotPose"][0]
            clock.t += 1.0
            agent._publish_pose(sid, np.array([1.0 + 2 * POSE_MIN_MOVE_M, 2.0, 0.3]))  # moved
            clock.t += 1.0
            agent._publish_pose(SubmapId("r1", 1), np.array([0.0, 0.0, 0.0]))  # new submap
            assert agent.emitted["RobotPose"][0] == sent + 2
            assert agent.publishing.poses_skipped == 12 - (1 + int(11 // POSE_HEARTBEAT_S))
            body = envelope.decode(agent.store.get(keys.robot_pose(r1.fleet, "r1")).payload).body
            assert body.global_pose is None and body.submap_seq == 1
        finally:
            agent.store.close()
            await close_all([r1])

    asyncio.run(main())
