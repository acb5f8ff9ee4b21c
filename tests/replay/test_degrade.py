"""Degraded variants of the raw logs: each does what it says, seeded, nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from agent.io.carmen import read_carmen
from agent.io.degrade import DegradeOptions, degrade
from agent.sensors import LaserScan, Odometry


@pytest.fixture(scope="module")
def aces(datasets):
    path = datasets / "carmen" / "aces.clf.gz"
    if not path.exists():
        pytest.fail(f"{path} missing: the raw CARMEN logs come with ../shared/datasets/")
    out = []
    for r in read_carmen(path):
        out.append(r)
        if len(out) >= 2000:
            break
    return out


def _scans(readings):
    return [r for r in readings if isinstance(r, LaserScan)]


def test_drop_half_keeps_every_other_scan_and_all_odometry(aces) -> None:
    out = degrade(aces, "drop_half")
    scans, kept = _scans(aces), _scans(out)
    assert [s.stamp for s in kept] == [s.stamp for s in scans[::2]]
    assert sum(isinstance(r, Odometry) for r in out) == sum(isinstance(r, Odometry) for r in aces)


def test_outliers_replace_five_percent_seeded(aces) -> None:
    before = [s.ranges.copy() for s in _scans(aces)]
    out = degrade(aces, "outliers", seed=3)
    assert all(np.array_equal(a, s.ranges) for a, s in zip(before, _scans(aces), strict=True))
    changed = [np.count_nonzero(a.ranges != b.ranges) for a, b in
               zip(_scans(aces), _scans(out), strict=True)]
    # 9 of 180 beams are redrawn (one may land on its old value only with probability 0)
    assert max(changed) == 9 and np.median(changed) == 9
    again = degrade(aces, "outliers", seed=3)
    assert all(np.array_equal(a.ranges, b.ranges) for a, b in
               zip(_scans(out), _scans(again), strict=True))
    other = degrade(aces, "outliers", seed=4)
    assert not all(np.array_equal(a.ranges, b.ranges) for a, b in
                   zip(_scans(out), _scans(other), strict=True))
    new = np.concatenate([b.ranges[a.ranges != b.ranges] for a, b in
                          zip(_scans(aces), _scans(out), strict=True)])
    assert new.min() >= 0.1 and new.max() <= 20.0


def test_time_offset_delays_odometry_only(aces) -> None:
    out = degrade(aces, "time_offset")
    stamps = [r.stamp for r in out]
    assert stamps == sorted(stamps)
    odo_in = [r for r in aces if isinstance(r, Odometry)]
    odo_out = [r for r in out if isinstance(r, Odometry)]
    assert np.allclose([b.stamp - a.stamp for a, b in zip(odo_in, odo_out, strict=True)], 0.1)
    assert [a.pose for a in odo_in] == [b.pose for b in odo_out]
    assert [s.stamp for s in _scans(aces)] == [s.stamp for s in _scans(out)]


def test_fov_cut_to_120_degrees(aces) -> None:
    out = degrade(aces, "fov120")
    a, b = _scans(aces)[0], _scans(out)[0]
    assert np.degrees(b.angles.min()) >= -60 - 1e-6 and np.degrees(b.angles.max()) <= 60 + 1e-6
    assert np.degrees(b.angles.max() - b.angles.min()) > 118
    # the beams kept are the same beams, pointing the same way
    k = int(np.argmin(np.abs(a.angles - b.angles[0])))
    assert np.isclose(a.angles[k], b.angles[0])
    assert np.array_equal(a.ranges[k:k + len(b.ranges)], b.ranges)
    with pytest.raises(ValueError, match="fov_deg must be"):
        degrade(aces, "fov120", options=DegradeOptions(fov_deg=0.0))
    between = LaserScan(stamp=0.0, ranges=np.ones(2, np.float32), angle_min=np.radians(0.5),
                        angle_increment=np.radians(1.0), range_max=10.0)
    with pytest.raises(ValueError, match="no beam"):
        degrade([between], "fov120", options=DegradeOptions(fov_deg=0.5))


def test_unknown_degradation() -> None:
    with pytest.raises(ValueError, match="unknown degradation"):
        degrade([], "fog")
