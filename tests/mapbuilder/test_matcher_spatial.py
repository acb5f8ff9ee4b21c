"""The spatial index's overlapping pairs equal the all-pairs computation it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.matcher.candidates import CandidateSelector, Footprint
from agent.mapbuilder.matcher.spatial import overlapping_pairs
from protocol.submap import SubmapId


def _all_pairs(b: np.ndarray, min_overlap: float):
    w = np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0])
    h = np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1])
    a = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    small = np.minimum(a[:, None], a[None, :])
    ov = np.where((w > 0) & (h > 0), np.clip(w, 0, None) * np.clip(h, 0, None)
                  / np.maximum(small, 1e-12), 0.0)
    ii, jj = np.nonzero(np.triu(ov >= min_overlap, k=1))
    return ii, jj, ov[ii, jj]


@pytest.mark.parametrize("n, min_overlap", [(0, 0.3), (1, 0.3), (2, 0.3), (400, 0.3),
                                            (400, 0.05), (60, 0.0)])
def test_pairs_equal_all_pairs(n, min_overlap):
    rng = np.random.default_rng(n)
    xy = rng.uniform(-200, 300, (n, 2))
    wh = rng.uniform(0.5, 70.0, (n, 2))  # boxes smaller and larger than an index cell
    boxes = np.c_[xy, xy + wh].reshape(-1, 4)
    if n >= 2:
        boxes[1] = boxes[0]  # identical boxes
    got = overlapping_pairs(boxes, min_overlap)
    want = _all_pairs(boxes, min_overlap) if n else (np.zeros(0),) * 3
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert np.allclose(got[2], want[2])


def test_gcs_candidates_use_every_overlapping_pair():
    fps = {SubmapId("r1", 0): Footprint((0.0, 0.0, 10.0, 10.0)),
           SubmapId("r2", 0): Footprint((5.0, 5.0, 15.0, 15.0)),
           SubmapId("r3", 0): Footprint((100.0, 100.0, 110.0, 110.0)),
           SubmapId("r4", 0): Footprint((101.0, 101.0, 109.0, 109.0))}
    pairs = CandidateSelector().gcs_candidates(fps)
    assert pairs == [(SubmapId("r3", 0), SubmapId("r4", 0))]  # r1/r2 overlap only 0.25


def _reference_gcs_candidates(sel: CandidateSelector, footprints, joined, now):
    """The per-pair selection the vectorised one replaced."""
    keys = sorted(footprints)
    boxes = np.array([footprints[k].box for k in keys])
    ii, jj, ovs = _all_pairs(boxes, sel.options.min_overlap)
    out = []
    for i, j, ov in zip(ii.tolist(), jj.tolist(), ovs.tolist(), strict=True):
        a, b = keys[i], keys[j]
        if not sel._eligible(a, b, set(joined)):
            continue
        last = sel.last_tried.get(frozenset((a, b)))
        if last is not None and now - last < sel.options.retry_after_s:
            continue
        target, source = (a, b) if (a.robot, a.seq) <= (b.robot, b.seq) else (b, a)
        out.append((-np.inf if last is None else last, -ov, target, source))
    out.sort(key=lambda t: (t[0], t[1]))
    return [(t, s) for _, _, t, s in out]


def test_gcs_candidates_equal_the_per_pair_selection():
    rng = np.random.default_rng(11)
    fps = {}
    for r in range(4):
        xy = np.cumsum(rng.normal(0, 3.0, (40, 2)), axis=0)
        for k, (x, y) in enumerate(xy):
            w, h = rng.uniform(8, 30, 2)
            fps[SubmapId(f"r{r}", k)] = Footprint((x, y, x + w, y + h))
    keys = sorted(fps)
    joined = {frozenset((keys[k], keys[k + 1])) for k in range(0, len(keys) - 1, 3)}
    sel = CandidateSelector()
    for n, pair in enumerate(sel.gcs_candidates(fps, joined, now=0.0)[:50]):
        sel.mark_tried(pair, float(n % 7))  # some tried recently, some long ago
    for now in (5.0, 31.0, 100.0):
        want = _reference_gcs_candidates(sel, fps, joined, now)
        assert sel.gcs_candidates(fps, joined, now) == want and want
