"""The console pushes what changes to an open page over its websocket: the whole state when
the page joins, then only changed tiles after a rebuild, robots when a pose arrives, the graph
when it changes; a slow page's outbox keeps only the newest message per slot."""

from __future__ import annotations

import asyncio

import numpy as np

from agent.runtime.codec import robot_pose_message, submap_messages
from agent.web.hub import Outbox
from protocol.submap import SubmapId
from tests.support.web_helpers import console_client, submap


async def until(ws, pred, timeout_s: float = 10.0) -> list[dict]:
    """Messages received until one satisfies ``pred`` (that one last)."""
    out = []
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        msg = await asyncio.wait_for(ws.receive_json(), max(0.01, deadline - loop.time()))
        out.append(msg)
        if pred(msg):
            return out


def test_join_then_changed_tiles_robots_and_graph(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path) as (agent, console, client, _ts):
            agent.global_map()  # a rebuild before any page opens: kept, cut when one does
            await asyncio.sleep(0.2)
            assert console.map_info is None and not console.tiles  # no page: no work
            ws = await client.ws_connect("/ws")
            first = await until(ws, lambda m: m["type"] == "map")
            kinds = [m["type"] for m in first]
            assert kinds[0] == "hello" and first[0]["agent"] == "gcs"
            tiles = [m for m in first if m["type"] == "tile"]
            assert tiles and all(m["replay"] for m in tiles)  # not news: no latency counted
            n_tiles = len(tiles)
            graph = next(m for m in first if m["type"] == "graph")
            assert {n["id"] for n in graph["nodes"]} == {"r1/0", "r1/1"}

            # one submap's new revision changes part of the map: only its tiles come
            sm = submap("r1", 1, seed=1)
            occ = sm.occupancy.copy()
            occ[10:20, 10:20] = 255
            new = type(sm)(sm.id, sm.resolution, sm.origin, occ, sm.vertical, stamp=2.0,
                           closed=True, revision=2)
            for out in submap_messages(agent.fleet, new, 1.0):
                agent._apply(out.body)
            agent.global_map()
            msgs = await until(ws, lambda m: m["type"] == "map")  # after its tiles
            info = msgs[-1]
            tiles = [m for m in msgs if m["type"] == "tile"]
            assert 1 <= info["changed"] == len(tiles) and (info["changed"] < n_tiles
                                                           or n_tiles == 1)
            assert all(not m.get("replay") and m["stamp"] == info["stamp"] and m["png"]
                       for m in tiles)

            # a robot pose: the robot appears, placed with its submap's pose
            out = robot_pose_message(agent.fleet, "r1", SubmapId("r1", 1),
                                     np.array([1.0, 0.5, 0.0]), 11.0)
            agent._apply(out.body)
            robots = (await until(ws, lambda m: m["type"] == "robots"
                                  and "r1" in m["robots"]))[-1]["robots"]
            pose1 = agent.graph.poses()[SubmapId("r1", 1)]
            x, y, _ = robots["r1"]["pose"]
            assert abs(x - (pose1[0] + 1.0 * np.cos(pose1[2]) - 0.5 * np.sin(pose1[2]))) < 1e-3
            assert abs(y - (pose1[1] + 1.0 * np.sin(pose1[2]) + 0.5 * np.cos(pose1[2]))) < 1e-3

            # the graph changes (an operator switch): a graph message says so
            agent.graph.switch("gps:r1:1", False, 1)
            g = (await until(ws, lambda m: m["type"] == "graph"))[-1]
            assert g["disabled"] == ["gps:r1:1"]
            agents = (await until(ws, lambda m: m["type"] == "agents"))[-1]
            assert agents["agents"]["gcs"]["link"] == "self"
            assert agents["console"]["pages"] == 1
            await ws.close()
    asyncio.run(go())


def test_an_outage_is_pushed_as_it_happens(tmp_path) -> None:
    from agent.transport.faults import FaultPlan

    plan = FaultPlan.model_validate({"link_down": [{"agent": "p0", "start_s": 5.0,
                                                    "end_s": 15.0}]})

    async def go():
        async with console_client(tmp_path, peers=1, faults=plan) as (agent, _c, client, _ts):
            ws = await client.ws_connect("/ws")
            faults = (await until(ws, lambda m: m["type"] == "faults"))[-1]
            (rule,) = faults["rules"]
            assert rule["kind"] == "link_down" and rule["active"] and rule["agents"] == ["p0"]
            row = (await until(ws, lambda m: m["type"] == "agents"
                               and "p0" in m["agents"]))[-1]["agents"]["p0"]
            assert row["link"] == "cut off"
            agent.test_clock.t = 20.0  # the window ends: the page hears it at once
            faults = (await until(ws, lambda m: m["type"] == "faults"
                                  and not m["rules"][0]["active"]))[-1]
            assert faults["clock"] >= 20.0
            await ws.close()
    asyncio.run(go())


async def _tiles_cut(console) -> None:
    while console.map_info is None:  # the whole cut done (tiles go out one by one before)
        await asyncio.sleep(0.01)


def test_the_outbox_keeps_the_newest_message_per_slot() -> None:
    async def go():
        box = Outbox()
        for i in range(1000):
            box.put("robots", f"r{i}")
            box.put(f"tile:{i % 3}:0", f"t{i}")
        assert box.ready.is_set()
        assert box.take() == ["r999", "t999", "t997", "t998"]  # slot order, newest content
        assert box.take() == [] and not box.ready.is_set()
    asyncio.run(go())
