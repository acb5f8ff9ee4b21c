"""Counting rejected payloads, and logging them once per interval rather than once per message.

A hostile or broken publisher can send thousands of bad payloads a second on keys it invents;
logging each one (or each new key) would let it fill the disk and drown the one line an operator
needs. :class:`RejectLog` counts every reject by reason (the codes of ``protocol.errors.REASONS``
and ``replay``), keeps one example key and message per reason, and writes at most one summary
line per ``interval_s`` of wall time::

    r1: rejected 5312 payloads in 10.0 s: schema=2100 (e.g. magicmap/f/robots/r1/pose: ...),
        msgpack=3212 (e.g. ...)

Totals stay available (``totals``) for the agent's stats and report. Pure bookkeeping: the
caller passes every reject in and calls :meth:`flush` on shutdown; no I/O but ``logging``.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable

log = logging.getLogger("agent.rejects")


class RejectLog:
    """``rejects.record(reason, key, detail)`` per bad payload; one log line per interval."""

    def __init__(self, agent_id: str, interval_s: float = 10.0,
                 logger: logging.Logger | None = None,
                 time_fn: Callable[[], float] = time.monotonic) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be positive, got {interval_s}")
        self.agent_id = agent_id
        self.interval_s = float(interval_s)
        self.log = logger or log
        self._time = time_fn
        self.totals: Counter[str] = Counter()
        self._window: Counter[str] = Counter()
        self._examples: dict[str, str] = {}
        self._window_start = self._time()
        self.lines_logged = 0

    def record(self, reason: str, key: str | None = None, detail: str = "") -> None:
        """Count one reject; logs a summary if the interval since the last one has passed."""
        self.totals[reason] += 1
        self._window[reason] += 1
        if reason not in self._examples:
            where = (key or "?")[:160]
            self._examples[reason] = f"{where}: {detail[:160]}" if detail else where
        if self._time() - self._window_start >= self.interval_s:
            self.flush()

    def record_error(self, key: str | None, err: Exception) -> None:
        """Count a ``DecodeError`` (or any error: its type name is the reason)."""
        reason = getattr(err, "reason", None) or type(err).__name__
        self.record(reason, key, getattr(err, "message", None) or str(err))

    def tick(self) -> str | None:
        """Call now and then (the agent's cycle does): logs a pending summary once its
        interval has passed, so the last burst before a quiet spell is not held back."""
        if self._window and self._time() - self._window_start >= self.interval_s:
            return self.flush()
        return None

    def flush(self) -> str | None:
        """Log (and return) the summary of the current interval, if anything was rejected."""
        now = self._time()
        span = now - self._window_start
        self._window_start = now
        if not self._window:
            return None
        n = sum(self._window.values())
        parts = ", ".join(f"{r}={c} (e.g. {self._examples[r]})"
                          for r, c in self._window.most_common())
        line = f"{self.agent_id}: rejected {n} payloads in {span:.1f} s: {parts}"
        self._window.clear()
        self._examples.clear()
        self.log.warning("%s", line)
        self.lines_logged += 1
        return line

    def as_dict(self) -> dict[str, int]:
        return dict(self.totals)


__all__ = ["RejectLog"]
