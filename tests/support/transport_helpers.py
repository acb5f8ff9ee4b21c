"""Helpers for tests that run real Zenoh sessions on loopback without cross-talk.

Every fleet gets a unique name and explicit ``tcp/127.0.0.1:<free port>`` endpoints with multicast
scouting off, so tests running side by side (or another engineer's run) never discover each other.
"""

from __future__ import annotations

import asyncio
import socket
import time
import uuid
from collections.abc import Callable

from agent.transport import Transport, TransportOptions
from agent.transport.faults import FaultPlan


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_fleet() -> str:
    return "t" + uuid.uuid4().hex[:12]


class FastClock:
    """Simulated time ``scale`` times faster than the wall, like ``agent.clock.SimClock``."""

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.scale

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(dt / self.scale)


class ManualClock:
    """A clock the test moves by hand (fault windows at exact times)."""

    scale = 1.0

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        """Until the test has moved the clock past ``now + dt``."""
        until = self.t + dt
        while self.t < until:
            await asyncio.sleep(0.01)


async def start_fleet(
    ids: list[str],
    fleet: str | None = None,
    clock: object | None = None,
    faults: dict[str, FaultPlan | None] | FaultPlan | None = None,
    **options: object,
) -> list[Transport]:
    """Start one transport per id; each listens on a fresh port and connects to the earlier ones."""
    fleet = fleet or unique_fleet()
    ports = [free_port() for _ in ids]
    out: list[Transport] = []
    for i, agent in enumerate(ids):
        opts = TransportOptions(
            listen=[f"tcp/127.0.0.1:{ports[i]}"],
            connect=[f"tcp/127.0.0.1:{p}" for p in ports[:i]],
            multicast_scouting=False,
            **options,
        )
        plan = faults.get(agent) if isinstance(faults, dict) else faults
        t = Transport(opts, fleet=fleet, agent_id=agent, clock=clock, faults=plan)
        await t.start()
        out.append(t)
    # Wait until every pair sees each other, so a test's first message is not lost to discovery.
    await wait_until(
        lambda: all(t.membership.announced >= (set(ids) - {t.agent_id}) for t in out), 10.0
    )
    return out


async def close_all(transports: list[Transport]) -> None:
    for t in transports:
        await t.close()


async def wait_until(pred: Callable[[], bool], timeout_s: float = 5.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(step)
    return pred()


async def declarations_reached(frm: Transport, to: Transport, timeout_s: float = 5.0) -> None:
    """Wait until ``frm`` has seen every subscriber/queryable ``to`` declared so far.

    Zenoh keeps declarations on a link in order, so once a probe subscriber declared *after* the
    real ones receives ``frm``'s put, the real ones are known to ``frm`` too. The probe uses the
    raw sessions, so it costs nothing from either transport's budget or counters.
    """
    key = f"magicmap-probe/{uuid.uuid4().hex}"  # outside every fleet: no handler sees it
    got = asyncio.Event()
    loop = asyncio.get_running_loop()
    sub = to._session.declare_subscriber(key, lambda s: loop.call_soon_threadsafe(got.set))
    try:
        deadline = time.monotonic() + timeout_s
        while not got.is_set():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{frm.agent_id} never saw {to.agent_id}'s declarations")
            frm._session.put(key, b"probe")
            try:
                await asyncio.wait_for(got.wait(), 0.05)
            except TimeoutError:
                pass
    finally:
        sub.undeclare()
