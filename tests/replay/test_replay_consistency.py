"""Free-space consistency: a submap laid on another of the same place at the true relative pose
puts its walls on walls; shifted or turned to a wrong pose, many land where the other saw free
space. The join check of the replay pipeline relies on that contrast."""

from __future__ import annotations

import numpy as np

from agent.geometry import compose, inverse, relative
from agent.replay.consistency import Overlay, overlay
from protocol.submap import SubmapId
from tests.support.synthetic_scans import build_submap, free_start, make_world, straight_path


def _pair():
    world = make_world(seed=3)
    start = free_start(world, np.random.default_rng(5), length_m=12.0)
    a = build_submap(world, straight_path(start, 4.0), SubmapId("a", 0), seed=1)
    b_start = compose(start, np.array([2.0, 0.3, 0.1]))
    b = build_submap(world, straight_path(b_start, 4.0), SubmapId("b", 0), seed=2)
    return a, b, relative(start, b_start)


def test_true_pose_has_little_conflict_and_wrong_poses_much() -> None:
    a, b, z = _pair()
    right = overlay(b, a, z)
    assert right.observed > 200, right
    assert right.conflict < 0.1, right
    for wrong in (compose(z, np.array([1.5, 0.0, 0.0])), compose(z, np.array([0.0, 0.0, 0.35]))):
        bad = overlay(b, a, wrong)
        assert bad.conflict > 2 * max(right.conflict, 0.1), (right, bad)


def test_no_overlap_and_sums() -> None:
    a, b, z = _pair()
    far = overlay(b, a, compose(z, np.array([500.0, 0.0, 0.0])))
    assert far == Overlay(0, 0) and far.conflict == 0.0
    there, back = overlay(b, a, z), overlay(a, b, inverse(z))
    assert back.conflict < 0.1, back  # the check holds both ways round
    total = there + back
    assert total.observed == there.observed + back.observed
    assert total.on_free == there.on_free + back.on_free
