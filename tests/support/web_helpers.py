"""A GCS agent of the real runtime, on a real loopback transport, with its console's real
aiohttp app served by aiohttp's test server: what the console tests share."""

from __future__ import annotations

import contextlib

import numpy as np
from aiohttp.test_utils import TestClient, TestServer

from agent.config import AgentConfig
from agent.runtime.agent import Agent
from agent.runtime.codec import submap_messages
from agent.store import Store
from agent.web.app import Console, ConsoleOptions
from protocol.messages import Constraint
from protocol.submap import Submap, SubmapId
from tests.support.runtime_helpers import Clock
from tests.support.transport_helpers import close_all, start_fleet, unique_fleet

TOKEN = "test-operator-token-0123456789"


def submap(robot: str, seq: int, seed: int = 0, side: int = 60) -> Submap:
    rng = np.random.default_rng(seed)
    occ = np.full((side, side), 128, np.uint8)
    occ[5:-5, 5:-5] = 0
    occ[rng.integers(5, side - 5, 30), rng.integers(5, side - 5, 30)] = 255
    return Submap(SubmapId(robot, seq), 0.1, (-3.0, -3.0), occ, np.zeros_like(occ),
                  stamp=1.0, closed=True, revision=1)


def gps(robot: str, seq: int, xy: tuple[float, float]) -> Constraint:
    return Constraint(id=f"gps:{robot}:{seq}", kind="gps", frm=SubmapId(robot, seq),
                      z=(xy[0], xy[1], 0.0), information=np.diag([1.0, 1.0, 1.0]).tolist(),
                      stamp=1.0, origin=robot)


@contextlib.asynccontextmanager
async def console_client(tmp_path, peers: int = 0, faults=None, **options):
    """``(agent, console, client, transports)``: a GCS agent holding two placed submaps
    (r1/0 at the origin, r1/1 4 m east), its console (updates running) behind a test client,
    and ``peers`` more transports in the same fleet (``faults``: the GCS's fault plan; the
    clock stands at 10 s until the test moves it)."""
    fleet = unique_fleet()
    clock = Clock(10.0)
    ts = await start_fleet(["gcs", *(f"p{i}" for i in range(peers))], fleet=fleet, clock=clock,
                           faults={"gcs": faults})
    (tmp_path / "token").write_text(TOKEN + "\n")
    cfg = AgentConfig.model_validate({
        "fleet": {"name": fleet}, "agent": {"id": "gcs", "role": "gcs", "master": True},
        "store": {"path": str(tmp_path / "gcs.sqlite")}, "security": {"insecure": True},
        "web": {"listen": "127.0.0.1:8080", "token_file": str(tmp_path / "token")}})
    agent = Agent(cfg, clock=clock)
    agent.store = Store(cfg.store.path)
    agent.transport = ts[0]
    for seq, xy in ((0, (0.0, 0.0)), (1, (4.0, 0.0))):
        for out in submap_messages(fleet, submap("r1", seq, seed=seq), 1.0):
            agent._apply(out.body)
        agent._apply(gps("r1", seq, xy))
    console = Console(agent, ConsoleOptions(tick_s=0.02, graph_min_s=0.0, robots_min_s=0.0,
                                            agents_s=0.1, **options))
    agent.web = console
    console.run_updates()
    client = TestClient(TestServer(console.app()))
    await client.start_server()
    try:
        agent.test_clock = clock
        yield agent, console, client, ts
    finally:
        await client.close()
        await console.close()
        await close_all(ts)
        agent.store.close()


def auth(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}
