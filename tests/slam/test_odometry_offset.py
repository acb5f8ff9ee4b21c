"""Odometry on another clock (``agent.slam.odometry_offset``): the laser's own turn between
scans, the offset found from it on the Intel log with and without a lag, and the re-stamping
stage's order and bookkeeping."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from agent.io.carmen import read_carmen
from agent.io.degrade import degrade
from agent.sensors import LaserScan, Odometry
from agent.slam.odometry_offset import OdometryRestamper, ScanTurn
from agent.slam.options import OdometryOffsetOptions

OPTIONS = OdometryOffsetOptions(enabled=True)


def _intel(datasets, seconds: float) -> list:
    log = datasets / "carmen" / "intel.clf.gz"
    if not log.exists():
        pytest.fail(f"dataset file missing: {log}", pytrace=False)
    readings = read_carmen(log)
    first = next(readings)
    return [first, *itertools.takewhile(lambda r: r.stamp - first.stamp < seconds, readings)]


def test_scan_turn_recovers_a_known_rotation_of_a_real_scan(datasets) -> None:
    scans = [r for r in _intel(datasets, 5.0) if isinstance(r, LaserScan)]
    scan = scans[-1]
    for deg in (-20.0, -3.3, 0.0, 1.7, 12.0):
        turns = ScanTurn(OPTIONS)
        assert turns.turn(scan) is None  # the first scan has nothing to turn from
        # the robot turned by deg: the same walls appear deg clockwise in its frame
        turned = dataclasses.replace(scan, angle_min=scan.angle_min - math.radians(deg))
        got = turns.turn(turned)
        assert got is not None and abs(math.degrees(got) - deg) < 0.3, (deg, got)


def test_a_lagging_odometry_is_found_and_re_stamped(datasets) -> None:
    readings = _intel(datasets, 150.0)
    lagged = degrade(readings, "time_offset")  # odometry stamped 0.1 s late
    rs = OdometryRestamper(OPTIONS)
    out = list(rs.restamp(lagged))
    assert [o for _, o in rs.changes] == [pytest.approx(0.1, abs=OPTIONS.step_s)], rs.changes
    assert rs.offset == pytest.approx(0.1, abs=OPTIONS.step_s)
    stamps = np.array([r.stamp for r in out])
    assert np.all(np.diff(stamps) >= 0), "out of stamp order"
    # nothing but odometry is touched, and only the odometry dropped at the change is missing
    others = [r for r in lagged if not isinstance(r, Odometry)]
    assert [r for r in out if not isinstance(r, Odometry)] == others
    odometry_in = sum(isinstance(r, Odometry) for r in lagged)
    assert sum(isinstance(r, Odometry) for r in out) == odometry_in - rs.dropped
    # after the change, each odometry reading is back at the stamp the log first gave it
    changed_at = rs.changes[0][0]
    original = np.array([r.stamp for r in readings if isinstance(r, Odometry)])
    late = np.array([r.stamp for r in out if isinstance(r, Odometry)
                     and r.stamp > changed_at + 1.0])
    assert len(late) > 100
    i = np.clip(np.searchsorted(original, late), 1, len(original) - 1)
    nearest = np.minimum(np.abs(original[i] - late), np.abs(original[i - 1] - late))
    assert nearest.max() < 1e-6 + OPTIONS.step_s


def test_odometry_on_the_laser_clock_is_left_alone(datasets) -> None:
    readings = _intel(datasets, 150.0)
    rs = OdometryRestamper(OPTIONS)
    out = list(rs.restamp(readings))
    assert rs.changes == [] and rs.offset == 0.0 and rs.dropped == 0
    assert out == readings  # the same readings, in the same order
    assert rs.estimator.scores is not None  # it did compare, and 0 s fitted best
    assert rs.estimator.candidates[int(np.argmin(rs.estimator.scores))] == pytest.approx(0.0)


def test_bad_readings_reach_the_front_end_and_do_not_poison_the_estimate(datasets) -> None:
    readings = degrade(_intel(datasets, 60.0), "time_offset")
    k = next(i for i, r in enumerate(readings) if isinstance(r, Odometry) and i > 1000)
    bad_pose = dataclasses.replace(readings[k], pose=(math.nan, 0.0, math.nan))
    bad_stamp = dataclasses.replace(readings[k + 1], stamp=math.nan)
    readings = [*readings[:k], bad_pose, bad_stamp, *readings[k + 2:]]
    rs = OdometryRestamper(OPTIONS)
    out = list(rs.restamp(readings))
    assert any(r is bad_stamp for r in out)
    assert any(isinstance(r, Odometry) and math.isnan(r.pose[2]) for r in out)
    assert rs.estimator.scores is not None and np.all(np.isfinite(rs.estimator.scores))


def test_a_live_source_pushed_one_reading_at_a_time_comes_out_as_a_log_does(datasets) -> None:
    import asyncio

    from agent.runtime.sensing import restamped

    lagged = degrade(_intel(datasets, 150.0), "time_offset")
    whole = OdometryRestamper(OPTIONS)
    expected = list(whole.restamp(lagged))

    async def live():
        for r in lagged:
            yield r

    async def drain(source):
        return [r async for r in source]

    pushed = OdometryRestamper(OPTIONS)
    got = asyncio.run(drain(restamped(live(), pushed)))
    assert got == expected
    assert pushed.changes == whole.changes != [] and pushed.dropped == whole.dropped
    # a log stays a plain iterator (the agent paces it to its clock)
    assert not hasattr(restamped(iter(lagged), OdometryRestamper(OPTIONS)), "__aiter__")
