"""Closed submaps held compressed: cells read back identical, the decoded-cell cache bounded."""

from __future__ import annotations

import numpy as np
import pytest

from agent.runtime import packed_submaps
from agent.runtime.fleet_graph import FleetGraph
from agent.runtime.packed_submaps import PackedSubmap, cache_stats, pack
from protocol.submap import Submap, SubmapId


def _submap(seq: int, closed: bool = True) -> Submap:
    rng = np.random.default_rng(seq)
    occ = np.full((120, 90), 128, np.uint8)
    occ[10:100, 5:80] = rng.choice([0, 255], size=(90, 75), p=[0.9, 0.1]).astype(np.uint8)
    vert = (rng.random((120, 90)) < 0.05).astype(np.uint8) * 77
    return Submap(SubmapId("r1", seq), 0.1, (-2.0, -3.0), occ, vert, 10.0 + seq, closed, 3)


def test_packed_cells_are_identical_and_read_only():
    sm = _submap(0)
    p = pack(sm)
    assert isinstance(p, PackedSubmap) and isinstance(p, Submap)
    assert p.packed_bytes < sm.occupancy.nbytes  # it is smaller than one raw channel
    assert np.array_equal(p.occupancy, sm.occupancy) and np.array_equal(p.vertical, sm.vertical)
    assert (p.id, p.origin, p.stamp, p.revision, p.shape) == (sm.id, sm.origin, sm.stamp, 3,
                                                              sm.shape)
    with pytest.raises(ValueError):
        p.occupancy[0, 0] = 1  # a consumer writing into shared cells would corrupt them
    assert pack(_submap(1, closed=False)).__class__ is Submap  # open ones stay as they are


def test_bad_channels_are_refused():
    with pytest.raises(ValueError):
        PackedSubmap(SubmapId("r1", 0), 0.1, (0.0, 0.0), np.zeros((4, 4), np.float32),
                     np.zeros((4, 4), np.uint8), 0.0, True)
    with pytest.raises(ValueError):
        PackedSubmap(SubmapId("r1", 0), 0.1, (0.0, 0.0), np.zeros((4, 4), np.uint8),
                     np.zeros((4, 5), np.uint8), 0.0, True)


def test_cache_is_bounded(monkeypatch):
    monkeypatch.setattr(packed_submaps, "CACHE_BYTES", 3 * 2 * 120 * 90)
    subs = [pack(_submap(k)) for k in range(10)]
    for s in subs:
        assert s.occupancy.shape == (120, 90)
    assert cache_stats()["cached_bytes"] <= 3 * 2 * 120 * 90
    assert np.array_equal(subs[0].occupancy, _submap(0).occupancy)  # evicted, decoded again


def test_fleet_graph_holds_closed_submaps_packed():
    g = FleetGraph()
    g.add_submap(_submap(0))
    g.add_submap(_submap(1, closed=False))
    assert isinstance(g.submaps[SubmapId("r1", 0)], PackedSubmap)
    assert not isinstance(g.submaps[SubmapId("r1", 1)], PackedSubmap)
    raw = FleetGraph(pack_closed=False)
    raw.add_submap(_submap(0))
    assert type(raw.submaps[SubmapId("r1", 0)]) is Submap
