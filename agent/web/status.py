"""An agent's figures of itself, for the console: traffic by class against its budget, store
size, cycle times, what it hears.

Every agent answers ``agents/<id>/status`` with :meth:`StatusProbe.answer` (robots too, so the
GCS's console can show them); the console's own agent is read directly. The answer is small
JSON (~1 kB): rates over the last ``window_s`` clock seconds, not since the start, so a burst
(a catch-up after an outage) shows when it happens.
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.transport import MessageClass


@dataclass(frozen=True, slots=True)
class StatusOptions:
    window_s: float = 10.0
    """Clock seconds the traffic rates are taken over."""
    cycles: int = 30
    """Last cycles the cycle-time figures summarise."""


def _class_bytes(stats: dict[str, Any]) -> dict[str, int]:
    classes = stats.get("classes", {})
    return {c.name: int(classes.get(c.name, {}).get("sent_bytes", 0)
                        + classes.get(c.name, {}).get("reply_bytes", 0)) for c in MessageClass}


def _summary(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median_ms": 0.0, "max_ms": 0.0}
    a = np.asarray(values, dtype=np.float64) * 1000.0
    return {"median_ms": round(float(np.median(a)), 2), "max_ms": round(float(a.max()), 2)}


class StatusProbe:
    """Reads one agent's figures; keeps the few samples a windowed rate needs."""

    def __init__(self, agent, options: StatusOptions | None = None) -> None:
        self.agent = agent
        self.options = options or StatusOptions()
        self._samples: deque[tuple[float, dict[str, int]]] = deque(maxlen=64)

    def status(self) -> dict[str, Any]:
        a = self.agent
        now = a.clock.now()
        t = a.transport
        stats = t.stats() if t is not None else {}
        sent = _class_bytes(stats)
        self._samples.append((now, sent))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.options.window_s:
            self._samples.popleft()
        t0, old = self._samples[0]
        dt = now - t0
        rate = {c: (round((sent[c] - old[c]) * 8 / 1000.0 / dt, 3) if dt > 0 else 0.0)
                for c in sent}
        budget = float(a.cfg.budget.bps)
        faults = getattr(t, "faults", None)
        cap = faults.bandwidth_cap_bps(a.id, now) if faults is not None else None
        cycles = a.cycle_log[-self.options.cycles:]
        store = Path(a.cfg.store.path)
        size = sum(p.stat().st_size for p in (store, Path(f"{store}-wal"))
                   if p.exists())
        return {
            "agent": a.id, "role": a.cfg.agent.role, "master": a.is_master, "clock": now,
            "pid": os.getpid(),
            "members": sorted(t.members()) if t is not None else [],
            "traffic_kbit_s": rate,
            "traffic_kbit_s_total": round(sum(rate.values()), 3),
            "budget_kbit_s": round((min(budget, cap) if cap else budget) / 1000.0, 3),
            "queued": {c: int(stats.get("classes", {}).get(c, {}).get("queued", 0))
                       for c in sent},
            "store_bytes": int(size),
            "store_items": int(a.store.count()) if a.store is not None else 0,
            "submaps": len(a.graph.submaps),
            "cycle": {k: _summary([c[k] for c in cycles if c.get(k)])
                      for k in ("optimize_s", "match_s", "build_s")},
            "sensors_done": bool(a.sensors_done),
            "rejects": int(sum(a.rejects.values())),
        }

    async def answer(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """The ``agents/<id>/status`` queryable."""
        return [(key, json.dumps(self.status()).encode())]
