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
        last = sel.tried_at(a, b)
        if last is not None and now - last < sel.options.retry_after_s:
            continue
        target, source = (a, b) if (a.robot, a.seq) <= (b.robot, b.seq) else (b, a)
        out.append((-np.inf if last is None else last, -ov, target, source))
    out.sort(key=lambda t: (t[0], t[1]))
    return [(t, s) for _, _, t, s in out]


def _walks(rng, robots: int, n: int) -> dict:
    """Footprints of ``robots`` random walks of ``n`` submaps each (8-30 m boxes)."""
    fps = {}
    for r in range(robots):
        xy = np.cumsum(rng.normal(0, 3.0, (n, 2)), axis=0)
        for k, (x, y) in enumerate(xy):
            w, h = rng.uniform(8, 30, 2)
            fps[SubmapId(f"r{r}", k)] = Footprint((x, y, x + w, y + h))
    return fps


def test_gcs_candidates_equal_the_per_pair_selection():
    rng = np.random.default_rng(11)
    fps = _walks(rng, 4, 40)
    keys = sorted(fps)
    joined = {frozenset((keys[k], keys[k + 1])) for k in range(0, len(keys) - 1, 3)}
    sel = CandidateSelector()
    for n, pair in enumerate(sel.gcs_candidates(fps, joined, now=0.0)[:50]):
        sel.mark_tried(pair, float(n % 7))  # some tried recently, some long ago
    for now in (5.0, 31.0, 100.0):
        want = _reference_gcs_candidates(sel, fps, joined, now)
        assert sel.gcs_candidates(fps, joined, now) == want and want


def test_pair_cache_holds_every_intersecting_pair_as_boxes_move_appear_and_go():
    """Across passes where some boxes creep (under the slack), some jump, some appear or
    leave and once nearly all move, the kept pairs hold every intersecting pair of the
    current boxes (the all-pairs computation), with the incremental path really taken."""
    from agent.mapbuilder.matcher.pair_cache import PairCache

    rng = np.random.default_rng(5)
    n = 300
    xy = rng.uniform(0, 400, (n, 2))
    wh = rng.uniform(5, 40, (n, 2))
    cache = PairCache(slack_m=1.0)
    present = np.ones(n, dtype=bool)
    for step in range(14):
        if step:
            creep = rng.random(n) < 0.5
            xy[creep] += rng.uniform(-0.3, 0.3, (int(creep.sum()), 2))
            jump = rng.random(n) < 0.03
            xy[jump] += rng.uniform(-20, 20, (int(jump.sum()), 2))
            present ^= rng.random(n) < 0.02
        if step == 9:
            xy += 5.0  # a loop closure moves the whole map: rebuilt
        ids = np.flatnonzero(present)
        boxes = np.c_[xy[ids], xy[ids] + wh[ids]]
        a, b = cache.pairs(ids, boxes)
        got = set(zip(a.tolist(), b.tolist(), strict=True))
        assert len(got) == len(a)  # no pair twice
        ii, jj, _ = _all_pairs(boxes, 1e-9)
        want = set(zip(ids[ii].tolist(), ids[jj].tolist(), strict=True))
        assert want <= got and all(u in present.nonzero()[0] for p in got for u in p)
    assert 1 < cache.rebuilds < 5 and cache.entered < 4 * n


def test_gcs_candidates_kept_between_passes_equal_a_fresh_selection():
    """A selector that keeps its pairs between passes proposes what a fresh one proposes
    after the footprints moved a little, a lot, or were joined."""
    rng = np.random.default_rng(2)
    fps = _walks(rng, 3, 50)
    kept = CandidateSelector()
    for step in range(6):
        moved = {}
        for k, fp in fps.items():
            d = rng.normal(0, 0.2 if step % 2 else 3.0) if rng.random() < 0.3 else 0.0
            moved[k] = Footprint(tuple(np.add(fp.box, d).tolist()))
        fps = moved
        fresh = CandidateSelector()
        for pair, t in kept.tried():
            fresh.mark_tried(pair, t)
        # pairs the kept selection proposed are joined meanwhile (a match was accepted)
        joined = {frozenset(p) for p in kept.gcs_candidates(fps, now=-1e9)[:3 * step]}
        want = fresh.gcs_candidates(fps, joined, now=10.0 * step)
        got = kept.gcs_candidates(fps, joined, now=10.0 * step)
        assert got == want and got
        for pair in got[:5]:
            kept.mark_tried(pair, 10.0 * step)
