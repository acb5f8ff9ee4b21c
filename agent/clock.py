"""The one clock every component of an agent reads: real time, or simulated time scaled from wall.

A simulated fleet runs faster than real time with real Zenoh traffic because every process derives
the same simulated time from the wall clock: ``now = (wall - start_wall) * scale``. Launch the
processes with the same ``start_wall`` and ``scale`` and they agree on simulated time to within the
hosts' wall-clock skew (none on one machine), with no messages exchanged for it. Everything that
waits (the mapbuilder cycle, the token bucket, sensor replay) sleeps on this clock, so "1 Hz" and
"10 kbit/s" mean per second of robot time.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    """What components need of time."""

    def now(self) -> float:
        """Seconds on this clock."""

    async def sleep(self, dt: float) -> None:
        """Wait ``dt`` seconds of this clock's time."""

    async def sleep_until(self, t: float) -> None:
        """Wait until ``now() >= t``."""

    def to_wall(self, dt: float) -> float:
        """Wall seconds that ``dt`` seconds of this clock take."""


class RealClock:
    """Wall time (Unix seconds)."""

    scale = 1.0

    def now(self) -> float:
        return time.time()

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(max(0.0, dt))

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))

    def to_wall(self, dt: float) -> float:
        return dt


class SimClock:
    """Simulated seconds since ``start_wall``, running ``scale`` times faster than the wall clock.

    ``now()`` is negative before ``start_wall``, so a launcher can set ``start_wall`` a little in
    the future and let every process reach the same simulated zero together.
    """

    def __init__(self, start_wall: float, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError(f"SimClock scale must be positive, got {scale}")
        self.start_wall = float(start_wall)
        self.scale = float(scale)

    def now(self) -> float:
        return (time.time() - self.start_wall) * self.scale

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(max(0.0, dt) / self.scale)

    async def sleep_until(self, t: float) -> None:
        # Re-check after waking: the event loop may wake a little early or late.
        while (remaining := t - self.now()) > 0:
            await asyncio.sleep(remaining / self.scale)

    def to_wall(self, dt: float) -> float:
        return dt / self.scale

    def __repr__(self) -> str:
        return f"SimClock(start_wall={self.start_wall:.3f}, scale={self.scale})"


def make_clock(kind: str, start_wall: float | None = None,
               scale: float = 1.0) -> RealClock | SimClock:
    """The clock a config asks for; a sim clock without ``start_wall`` starts now."""
    if kind == "real":
        return RealClock()
    if kind == "sim":
        return SimClock(time.time() if start_wall is None else start_wall, scale)
    raise ValueError(f"unknown clock kind {kind!r}; use 'real' or 'sim'")
