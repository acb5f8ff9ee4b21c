"""Vectorised ray casting against the per-beam reference and hand-computed ranges."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.sim.raycast import BeamPattern, SegmentIndex, box_segments, cast, cast_naive

LMS = BeamPattern(-0.75 * np.pi, np.deg2rad(0.5), 541, 20.0)


def _cast_all(poses, segments, pattern=LMS):
    owner = np.repeat(np.arange(len(poses)), len(segments))
    return cast(np.asarray(poses, float), pattern, owner, np.tile(segments, (len(poses), 1)))


def test_square_room_ranges_match_geometry():
    # Sensor at the centre of a 4 m square facing +x: beam 270 (angle 0) hits x=2 at 2 m,
    # the 45-degree beam hits the corner at 2*sqrt(2) m, the -90-degree beam the south wall.
    room = np.array([[-2, -2, 2, -2], [2, -2, 2, 2], [2, 2, -2, 2], [-2, 2, -2, -2]], float)
    r = _cast_all([[0.0, 0.0, 0.0]], room)[0]
    k = lambda deg: int(round((np.deg2rad(deg) - LMS.angle_min) / LMS.increment))  # noqa: E731
    # Ranges are computed in float32: micrometres, far below the 1 cm range noise.
    assert r[k(0)] == pytest.approx(2.0, abs=1e-5)
    assert r[k(45)] == pytest.approx(2 * np.sqrt(2), abs=1e-5)
    assert r[k(-90)] == pytest.approx(2.0, abs=1e-5)
    assert r[k(30)] == pytest.approx(2.0 / np.cos(np.deg2rad(30)), abs=1e-5)
    assert np.isfinite(r).all()


def test_wall_behind_the_scanner_is_not_seen_and_wrap_is_handled():
    # A wall straight behind (outside the 270 deg fan) and one crossing the +-pi seam.
    behind = np.array([[-3.0, -0.5, -3.0, 0.5]])
    assert np.isinf(_cast_all([[0, 0, 0]], behind)).all()
    seam = np.array([[-3.0, -4.0, -3.0, 4.0]])       # spans angles ~127..233 deg
    r = _cast_all([[0, 0, 0]], seam)[0]
    ref = cast_naive(np.zeros(3), LMS, seam)
    np.testing.assert_allclose(np.where(np.isfinite(r), r, -1), np.where(np.isfinite(ref), ref, -1),
                               atol=1e-5)
    assert np.isfinite(r).sum() > 0


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_vectorised_cast_equals_per_beam_reference(seed):
    rng = np.random.default_rng(seed)
    segs = rng.uniform(-10, 10, (12, 4))
    pose = np.r_[rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)]
    fast = _cast_all([pose], segs)[0]
    slow = cast_naive(pose, LMS, segs)
    # Beams that graze a segment end can differ by which side of the end they fall; compare
    # elsewhere. The fast path is float32: at grazing incidence that costs up to ~0.1 mm, a
    # hundredth of the 1 cm range noise.
    both = np.isfinite(fast) & np.isfinite(slow)
    np.testing.assert_allclose(fast[both], slow[both], rtol=1e-5, atol=1e-4)
    assert (np.isfinite(fast) != np.isfinite(slow)).sum() <= 2


def test_segment_index_keeps_every_segment_in_range():
    rng = np.random.default_rng(3)
    segs = rng.uniform(0, 100, (400, 4))
    segs[:, 2:] = segs[:, :2] + rng.uniform(-3, 3, (400, 2))
    index = SegmentIndex(segs, 100, 100, reach=20.0)
    poses = np.c_[rng.uniform(0, 100, (30, 2)), rng.uniform(-np.pi, np.pi, 30)]
    owner, seg = index.candidates(poses[:, :2])
    culled = cast(poses, LMS, owner, segs[seg])
    full = _cast_all(poses, segs)
    full = np.where(full < 20.0, full, np.inf)
    culled = np.where(culled < 20.0, culled, np.inf)
    np.testing.assert_array_equal(culled, full)


def test_box_segments_are_closed_rectangles():
    sides = box_segments(np.array([[1.0, 2.0]]), np.array([np.pi / 2]), 0.6, 0.5)[0]
    assert sides.shape == (4, 4)
    np.testing.assert_allclose(sides[:, 2:], np.roll(sides[:, :2], -1, axis=0))
    xs, ys = sides[:, 0], sides[:, 1]
    assert xs.max() - xs.min() == pytest.approx(0.5)   # rotated: width along x
    assert ys.max() - ys.min() == pytest.approx(0.6)
