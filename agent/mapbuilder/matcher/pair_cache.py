"""The GCS's footprint pairs kept between matching passes: only the boxes that moved are
looked up again.

A matching pass on the GCS needs every pair of submap footprints that overlap. Recomputed
from scratch, that is a spatial-index pass over every box each time (and on a 500 m x 500 m
map the pairs grow with the square of the submaps per street). Between two passes most
footprints do not move: a local optimisation moves a neighbourhood, a submap closes here and
there. So :class:`PairCache` keeps a superset: the pairs whose boxes, each grown by
``slack_m`` on every side, intersected when the boxes were last entered. A box that has moved
by at most ``slack_m`` (every coordinate) since it was entered lies inside its grown entered
box, so any two current boxes that intersect have grown entered boxes that intersect: the
superset holds every intersecting pair, and the caller's exact overlap test on the current
boxes gives exactly what a full recomputation gives. Boxes that moved further (or are new)
are entered again and matched against every box, in one vectorised comparison; when more
than ``rebuild_share`` of them moved (a loop closure bent the map) the set is rebuilt with the
spatial index.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.spatial import overlapping_pairs

SLACK_M = 1.0


def _intersect(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``(len(a), len(b))``: boxes of ``a`` and ``b`` intersect with a positive area."""
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    return (w > 0) & (h > 0)


class PairCache:
    """Pairs ``(a, b)``, ``a < b``, of caller-chosen integer ids (see the module docstring)."""

    def __init__(self, slack_m: float = SLACK_M, rebuild_share: float = 0.25) -> None:
        if not slack_m >= 0:
            raise ValueError("PairCache: slack_m >= 0")
        self.slack_m = slack_m
        self.rebuild_share = rebuild_share
        self._at = np.zeros((0, 4))  # box of each id when it was last entered
        self._in = np.zeros(0, dtype=bool)  # id entered (and still present)
        self._a = np.zeros(0, dtype=np.int64)
        self._b = np.zeros(0, dtype=np.int64)
        self.rebuilds = 0
        self.entered = 0  # boxes entered again since creation (for reports and tests)

    def _grown(self, ids: NDArray[np.int64]) -> NDArray[np.float64]:
        s = self.slack_m
        return self._at[ids] + np.array([-s, -s, s, s])

    def pairs(self, ids: NDArray[np.int64], boxes: NDArray[np.float64]
              ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """A superset of the pairs of ``ids`` (distinct, non-negative) whose ``boxes``
        ``(n, 4)`` (``xmin, ymin, xmax, ymax``) intersect; ids not given are forgotten."""
        ids = np.asarray(ids, dtype=np.int64)
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        cap = int(ids.max()) + 1 if len(ids) else 0
        if cap > len(self._in):
            grow = cap - len(self._in)
            self._at = np.concatenate([self._at, np.zeros((grow, 4))])
            self._in = np.concatenate([self._in, np.zeros(grow, dtype=bool)])
        present = np.zeros(len(self._in), dtype=bool)
        present[ids] = True
        moved = ~self._in[ids] | (np.abs(boxes - self._at[ids]).max(axis=1) > self.slack_m)
        changed = np.zeros(len(self._in), dtype=bool)
        changed[ids[moved]] = True
        stale = changed | (self._in & ~present)
        self._in &= present
        self._at[ids[moved]] = boxes[moved]
        self.entered += int(moved.sum())
        if int(moved.sum()) > self.rebuild_share * len(ids) or not self._in.any():
            self._at[ids] = boxes
            self._in[:] = False
            self._in[ids] = True
            i, j, _ = overlapping_pairs(self._grown(ids), 1e-12)  # positive-area overlaps
            a, b = ids[i], ids[j]
            self._a, self._b = np.minimum(a, b), np.maximum(a, b)
            self.rebuilds += 1
            return self._a, self._b
        keep = ~(stale[self._a] | stale[self._b])
        self._in[ids] = True
        new = ids[moved]
        if len(new):
            grown = self._grown(ids)
            found = [np.nonzero(_intersect(self._grown(new[k:k + 128]), grown))
                     for k in range(0, len(new), 128)]  # bounded temporaries
            a = np.concatenate([new[k * 128 + ci] for k, (ci, _) in enumerate(found)])
            b = np.concatenate([ids[oi] for _, oi in found])
            # a pair of two entered boxes is found from both ends: keep it once
            once = (a != b) & (~changed[b] | (a < b))
            a, b = a[once], b[once]
            self._a = np.concatenate([self._a[keep], np.minimum(a, b)])
            self._b = np.concatenate([self._b[keep], np.maximum(a, b)])
        else:
            self._a, self._b = self._a[keep], self._b[keep]
        return self._a, self._b
