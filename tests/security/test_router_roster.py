"""``magicmap router`` follows roster updates: after a signed roster revokes a robot, the router
reopens its session under the new ACL and a revoked robot's puts no longer cross it, while the
others' do, over real mTLS Zenoh sessions on loopback, with no restart."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
import uuid

import pytest
import zenoh

from agent.security.material import new_fleet_material, update_fleet
from agent.security.zenoh_security import apply_security, for_agent
from agent.transport.router import RouterOptions, RouterState, serve
from tests.support.fleet_support import wait_for

pytestmark = pytest.mark.slow


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(ep: str, m, agent: str) -> zenoh.Session:
    """A client of the router with its own certificate and no ACL of its own (a compromised
    host's config: only the router's ACL stands in its way), retrying its link quickly."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 100, "period_max_ms": 300, "period_increase_factor": 2}))
    apply_security(c, for_agent(m.root, agent, m.fleet, {}))
    return zenoh.open(c)


def test_the_router_cuts_a_revoked_robot_after_a_roster_update(tmp_path):
    fleet = "f" + uuid.uuid4().hex[:8]
    m = new_fleet_material(tmp_path / "keys", fleet,
                           {"gcs": "master", "r1": "robot", "r2": "robot", "rt": "router"})
    port = _port()
    opts = RouterOptions(id="rt", listen=[f"tcp/127.0.0.1:{port}"], material=m.root)
    state = RouterState()
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    failed: list[BaseException] = []

    def run_router() -> None:
        try:
            loop.run_until_complete(serve(opts, stop, state))
        except BaseException as err:  # noqa: BLE001 - reported by the test below
            failed.append(err)

    thread = threading.Thread(target=run_router, daemon=True)
    thread.start()
    ep = f"tls/127.0.0.1:{port}"
    f = f"magicmap/{fleet}"
    k1, k2 = f"{f}/robots/r1/pose", f"{f}/robots/r2/pose"
    got: list[str] = []
    try:
        assert wait_for(lambda: state.roster_version == 1 or failed, 10.0) and not failed, failed
        with (_client(ep, m, "gcs") as gcs, _client(ep, m, "r1") as r1,
              _client(ep, m, "r2") as r2):
            gcs.declare_subscriber(f"{f}/**", lambda s: got.append(str(s.key_expr)))

            def both_heard() -> bool:
                r1.put(k1, b"x")
                r2.put(k2, b"x")
                return k1 in got and k2 in got

            assert wait_for(both_heard, 10.0), f"the router relayed only {set(got)}"
            update_fleet(m.root, revoke=["r2"])
            assert wait_for(lambda: state.reopens == 1, 10.0), "the router did not reopen"
            assert state.roster_version == 2
            got.clear()

            def r1_heard_again() -> bool:  # the links came back after the reopen
                r1.put(k1, b"x")
                r2.put(k2, b"x")
                return k1 in got

            assert wait_for(r1_heard_again, 15.0), "r1 was not relayed after the reopen"
            assert wait_for(lambda: bool(list(r2.info.routers_zid())), 10.0), "r2 not relinked"
            for _ in range(5):  # r2 keeps publishing, its link up again
                r2.put(k2, b"x")
                r1.put(k1, b"x")
                time.sleep(0.1)
            time.sleep(0.3)
            assert k2 not in got, "the revoked robot's put crossed the router"
            assert state.reopens == 1  # one reopen per roster update
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10.0)
    assert not thread.is_alive() and not failed, failed
