"""Split one robot's log into N consecutive segments, each a "robot" with its own unknown start.

The usual way to test multi-robot mapping on single-robot data (datasets README): the log is cut
into N pieces of equal duration; every piece's odometry is re-expressed relative to its first
pose, so each segment starts at (0, 0, 0) in a frame nobody knows, and inter-robot matching must
recover the alignment. With ``concurrent=True`` every segment's stamps are shifted so that its
first reading has the log's first stamp, so the "robots" run side by side;
``Segment.stamp_offset`` maps a segment's stamps back to the log's (so the relations files
still score the merged result).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import compose, inverse
from agent.sensors import Odometry, SensorReading


@dataclass
class Segment:
    robot: str
    start: float
    """Log stamp where the segment begins (inclusive)."""
    end: float
    """Log stamp where it ends (exclusive, except for the last segment)."""
    stamp_offset: float
    """Add to a segment stamp to get the log stamp."""
    odometry_origin: tuple[float, float, float] | None
    """The log-odometry pose that became the segment's (0, 0, 0)."""
    readings: list[SensorReading] = field(default_factory=list)

    def log_stamp(self, stamp: float | np.ndarray) -> float | np.ndarray:
        return stamp + self.stamp_offset


def split_log(readings: Iterable[SensorReading], n: int, overlap: float = 0.0,
              concurrent: bool = False, prefix: str = "seg") -> list[Segment]:
    """Cut ``readings`` (in stamp order) into ``n`` segments of equal duration.

    ``overlap`` seconds are added to the end of every segment but the last, so consecutive
    "robots" see the same place for a while (the matcher needs common ground). Raises ValueError
    for n < 1, a negative overlap, readings out of stamp order, or an empty log.
    """
    if n < 1:
        raise ValueError(f"split_log: need at least one segment, got n={n}")
    if overlap < 0:
        raise ValueError(f"split_log: overlap must be >= 0 s, got {overlap}")
    items = list(readings)
    if not items:
        raise ValueError("split_log: the log has no readings")
    stamps = np.array([r.stamp for r in items])
    if np.any(np.diff(stamps) < 0):
        k = int(np.flatnonzero(np.diff(stamps) < 0)[0])
        raise ValueError(f"split_log: readings out of stamp order at index {k + 1} "
                         f"({stamps[k + 1]} after {stamps[k]})")
    t0, t1 = float(stamps[0]), float(stamps[-1])
    bounds = np.linspace(t0, t1, n + 1)
    segments = []
    for k in range(n):
        lo = float(bounds[k])
        hi = float(bounds[k + 1]) + (overlap if k < n - 1 else 0.0)
        last = k == n - 1
        i0 = int(np.searchsorted(stamps, lo, side="left"))
        i1 = len(items) if last else int(np.searchsorted(stamps, hi, side="left"))
        chunk = items[i0:i1]
        offset = (chunk[0].stamp - t0) if concurrent and chunk else 0.0
        origin = next((r.pose for r in chunk if isinstance(r, Odometry)), None)
        segments.append(Segment(robot=f"{prefix}{k + 1}", start=lo, end=min(hi, t1),
                                stamp_offset=offset, odometry_origin=origin,
                                readings=_reframe(chunk, origin, offset)))
    return segments


def _reframe(chunk: list[SensorReading], origin: tuple[float, float, float] | None,
             offset: float) -> list[SensorReading]:
    """Odometry relative to ``origin`` and every stamp shifted back by ``offset``."""
    if not chunk:
        return []
    odo_idx = [i for i, r in enumerate(chunk) if isinstance(r, Odometry)]
    out = list(chunk)
    if odo_idx and origin is not None:
        poses = np.array([chunk[i].pose for i in odo_idx])
        local = compose(inverse(np.asarray(origin)), poses)
        for i, p in zip(odo_idx, local.tolist(), strict=True):
            out[i] = dataclasses.replace(chunk[i], pose=tuple(p))
    if offset:
        out = [dataclasses.replace(r, stamp=r.stamp - offset) for r in out]
    return out
