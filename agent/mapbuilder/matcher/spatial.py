"""A uniform-grid spatial index of axis-aligned boxes: which pairs of boxes overlap, without
comparing every pair (the GCS's candidate selection over thousands of submap footprints).

Each box is entered into every grid cell it touches (cells of ``cell_m``, about a submap's
size, so a box touches a handful); two boxes can overlap only if they share a cell. The pairs
sharing a cell are found by sorting (cell, box) entries, vectorised, and deduplicated; their
overlap is then computed exactly as the all-pairs version did. The cost grows with the number
of boxes times their neighbours, not with its square.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

CELL_M = 32.0


def overlapping_pairs(boxes: NDArray[np.float64], min_overlap: float, cell_m: float = CELL_M
                      ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """``(i, j, overlap)`` with ``i < j`` for every pair of ``boxes`` ``(N, 4)``
    (``xmin, ymin, xmax, ymax``) whose intersection over the smaller area is at least
    ``min_overlap``, ordered by ``(i, j)``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = len(b)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if n < 2:
        return empty
    if min_overlap <= 0:  # every pair qualifies, touching or not
        i, j = np.triu_indices(n, k=1)
        return i.astype(np.int64), j.astype(np.int64), _overlap(b, i, j)
    c0 = np.floor(b[:, :2] / cell_m).astype(np.int64)
    c1 = np.floor(b[:, 2:] / cell_m).astype(np.int64)
    span = np.maximum(c1 - c0 + 1, 1)
    counts = span[:, 0] * span[:, 1]
    owner = np.repeat(np.arange(n), counts)
    k = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = c0[owner, 0] + k % span[owner, 0]
    cy = c0[owner, 1] + k // span[owner, 0]
    cell = (cx - cx.min()) * (cy.max() - cy.min() + 1) + (cy - cy.min())
    order = np.lexsort((owner, cell))
    cell, owner = cell[order], owner[order]
    # every entry pairs with the later entries of its run (the boxes sharing its cell)
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    run_end = np.repeat(np.r_[starts[1:], len(cell)], np.diff(np.r_[starts, len(cell)]))
    later = run_end - np.arange(len(cell)) - 1
    if later.sum() == 0:
        return empty
    first = np.repeat(np.arange(len(cell)), later)
    offset = np.arange(later.sum()) - np.repeat(np.cumsum(later) - later, later)
    i, j = owner[first], owner[first + 1 + offset]
    i, j = np.minimum(i, j), np.maximum(i, j)
    key = np.unique(i * n + j)
    i, j = key // n, key % n
    ov = _overlap(b, i, j)
    keep = ov >= min_overlap
    return i[keep], j[keep], ov[keep]


def _overlap(b: NDArray[np.float64], i: NDArray[np.int64], j: NDArray[np.int64]
             ) -> NDArray[np.float64]:
    """Intersection area of boxes ``i`` and ``j`` over the smaller one's area."""
    w = np.minimum(b[i, 2], b[j, 2]) - np.maximum(b[i, 0], b[j, 0])
    h = np.minimum(b[i, 3], b[j, 3]) - np.maximum(b[i, 1], b[j, 1])
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    small = np.minimum(area[i], area[j])
    return np.where((w > 0) & (h > 0), np.clip(w, 0, None) * np.clip(h, 0, None)
                    / np.maximum(small, 1e-12), 0.0)
