"""Splitting one log into N robots with unknown start frames."""

from __future__ import annotations

import numpy as np
import pytest

from agent.geometry import compose, relative
from agent.io.split import split_log
from agent.sensors import LaserScan, Odometry


def _log(n=100):
    out = []
    for k in range(n):
        t = 100.0 + 0.5 * k
        out.append(Odometry(stamp=t, pose=(0.1 * k, 0.02 * k, 0.01 * k)))
        out.append(LaserScan(stamp=t, ranges=np.ones(3, np.float32), angle_min=0,
                             angle_increment=0.1, range_max=10))
    return out


def test_segments_start_at_identity_and_keep_relative_motion():
    log = _log()
    segs = split_log(log, 3)
    assert [s.robot for s in segs] == ["seg1", "seg2", "seg3"]
    assert sum(len(s.readings) for s in segs) == len(log)
    for s in segs:
        odo = [r for r in s.readings if isinstance(r, Odometry)]
        assert odo[0].pose == pytest.approx((0, 0, 0), abs=1e-12)
        # Relative motion between any two readings is preserved.
        stamps = {r.stamp for r in odo}
        orig = np.array([r.pose for r in log if isinstance(r, Odometry) and r.stamp in stamps])
        local = np.array([r.pose for r in odo])
        np.testing.assert_allclose(relative(local[0], local[-1]), relative(orig[0], orig[-1]),
                                   atol=1e-12)
        np.testing.assert_allclose(compose(s.odometry_origin, local[-1]), orig[-1], atol=1e-12)


def test_overlap_and_concurrent_stamps():
    segs = split_log(_log(), 2, overlap=5.0, concurrent=True)
    a, b = segs
    assert a.readings[0].stamp == pytest.approx(100.0)
    assert b.readings[0].stamp == pytest.approx(100.0)        # both "robots" start together
    assert b.log_stamp(b.readings[0].stamp) == pytest.approx(125.0)   # first reading >= start
    assert b.start == pytest.approx(124.75)
    last_a = a.log_stamp(a.readings[-1].stamp)
    assert last_a > b.start + 4.0                             # they overlap by the 5 s


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="at least one"):
        split_log(_log(), 0)
    with pytest.raises(ValueError, match="no readings"):
        split_log([], 2)
    with pytest.raises(ValueError, match="out of stamp order"):
        split_log(list(reversed(_log(5))), 2)
