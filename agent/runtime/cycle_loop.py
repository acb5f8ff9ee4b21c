"""An agent's mapbuilder cycle on its clock (docs/agent.md, "The cycle"): every period it
optimises (the master also decides lockdowns), matches in a worker thread within the matcher's
duty share, rebuilds the global map at its own rate, and does the once-a-cycle housekeeping
(reject-log summary, roster poll, the insecure warning). Each cycle's figures go to ``log``.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any

from agent.runtime.codec import lockdown_message, match_message


@dataclass
class CycleLoop:
    """Runs ``agent``'s cycle until its stop event is set; lockdowns and matches are emitted
    through ``agent._emit`` (persisted, published, applied)."""

    agent: Any
    log: list[dict[str, float]] = field(default_factory=list)
    _matcher_free_at: float = 0.0
    _matcher_warm: bool = False  # a pass has searched: the GPU device and pipelines exist
    _last_map_build: float = -1e18

    async def run(self) -> None:
        a = self.agent
        cfg = a.cfg.cycle
        period = 1.0 / cfg.rate_hz
        map_period = 1.0 / cfg.map_rate_hz if cfg.map_rate_hz > 0 else None
        next_t = a.clock.now()
        while not a._stop.is_set():
            next_t += period
            await a.clock.sleep_until(next_t)
            if a.clock.now() - next_t > 5 * period:
                next_t = a.clock.now()  # fell far behind: skip, don't burst
            now = a.clock.now()
            res = a.cycle.step(now, match=False)
            for sid, pose, epoch in res.lockdowns:
                a._emit(lockdown_message(a.fleet, sid, pose, epoch, now), stamp=now)
            if a.cycle.options.matcher and time.perf_counter() >= self._matcher_free_at:
                await self._match_in_thread(res)
            build_s = 0.0
            if map_period is not None and now - self._last_map_build >= map_period:
                t0 = time.perf_counter()
                a.global_map()
                build_s = time.perf_counter() - t0
                self._last_map_build = now
            self.log.append({
                "t": now, "optimize_s": res.optimize_s, "match_s": res.match_s,
                "build_s": build_s, "iterations": res.iterations,
                "matches_tried": res.matches_tried, "matches": len(res.matches),
                "lockdowns": len(res.lockdowns), "nodes": len(a.graph.graph),
            })
            a.reject_log.tick()
            a.security.poll()  # a newer roster.json: revocations and rotations at once,
            await a.security.apply_roster(a.transport)  # and the Zenoh ACL (if it changed)
            a.security.warn_insecure()
            await asyncio.sleep(0)

    async def _match_in_thread(self, res) -> None:
        """One matching pass in a worker thread on a snapshot of the graph (the loop keeps
        receiving and sending meanwhile), then the matcher held off to keep its duty share
        (from the second pass that searched on: the first one's time is mostly set-up)."""
        a = self.agent
        snap = a.cycle.snapshot()
        t0 = time.perf_counter()
        tried, found = await asyncio.to_thread(a.cycle.match, snap, a.clock.now())
        spent = time.perf_counter() - t0
        res.match_s += spent
        res.matches_tried += tried
        for t, s, z, info, score in found:
            now = a.clock.now()
            a._emit(match_message(a.fleet, a.id, t, s, z, info, score, now), stamp=now)
            res.matches.append((t, s, z, info, score))
        if not self._matcher_warm:
            # the first search also opens the GPU device and builds its pipelines (seconds on
            # lavapipe, once): held off for that, a robot's matcher sat out most of a short
            # mission, and whether it matched at all depended on the machine's load
            self._matcher_warm = tried > 0
            return
        duty = a.cycle.options.matcher_duty
        self._matcher_free_at = time.perf_counter() + spent * (1.0 - duty) / duty
