"""A revocation reaches Zenoh's ACL without a restart: the agent's transport reopens its session
with the new roster's rules, and a revoked robot's puts are no longer even delivered to the
agent (the envelope check refused them already; now the link does too), over real mTLS
sessions on loopback."""

from __future__ import annotations

import asyncio
import json
import socket
import time
import uuid
from types import SimpleNamespace

import pytest
import zenoh

from agent.security.material import new_fleet_material, update_fleet
from agent.security.runtime import AgentSecurity
from agent.security.zenoh_security import apply_security, for_agent
from agent.transport import Transport, TransportOptions

pytestmark = pytest.mark.slow

ROLES = {"gcs": "master", "r1": "robot", "r2": "robot"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peer(ep: str, m, agent: str) -> zenoh.Session:
    """A robot's raw session with its own certificate and no ACL of its own (a compromised
    host's config: only the receiving agent's ACL stands in its way)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("scouting/multicast/enabled", "false")
    apply_security(c, for_agent(m.root, agent, m.fleet, {}))
    return zenoh.open(c)


async def _until(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.05)
    return pred()


def test_a_revoked_robot_is_cut_off_by_the_acl_without_a_restart(tmp_path):
    fleet = "f" + uuid.uuid4().hex[:8]
    m = new_fleet_material(tmp_path / "keys", fleet, ROLES)
    port = _port()
    cfg = SimpleNamespace(material=m.root, insecure=False, zenoh_tls=True, verify_name=True,
                          roster_poll_s=0.1)
    sec = AgentSecurity(cfg, "gcs", fleet, role="gcs", master=True)
    opts = sec.transport_options(TransportOptions(
        listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False, budget_bps=None))
    got: list[str] = []

    async def main() -> dict:
        t = Transport(opts, fleet, "gcs")
        await t.start()
        t.subscribe(f"magicmap/{fleet}/**", lambda k, p: got.append(k))
        r1, r2 = (_peer(f"tls/127.0.0.1:{port}", m, a) for a in ("r1", "r2"))
        k1 = f"magicmap/{fleet}/robots/r1/pose"
        k2 = f"magicmap/{fleet}/robots/r2/pose"
        try:
            out = {}
            for phase in ("before", "after"):
                if phase == "after":
                    update_fleet(m.root, revoke=["r2"])
                    assert sec.poll(force=True) is not None
                    assert await sec.apply_roster(t)  # the session reopened, new ACL
                    assert not await sec.apply_roster(t)  # and only once per roster
                got.clear()
                # r1 (still a member) proves the agent's session is up and delivering, through
                # the subscriber declared before the reopen
                assert await _until(lambda: (r1.put(k1, b"x"), k1 in got)[1], 15.0), phase
                for _ in range(5):
                    r2.put(k2, b"x")
                    await asyncio.sleep(0.1)
                r1.put(k1, b"x")  # after r2's puts on the same path: they had their chance
                await asyncio.sleep(0.5)
                out[phase] = got.count(k2)
            return out
        finally:
            r1.close()
            r2.close()
            await t.close()

    out = asyncio.run(main())
    assert out["before"] > 0, out  # its own pose key: allowed while it is a member
    assert out["after"] == 0, out  # revoked: the reopened session's ACL drops its puts
