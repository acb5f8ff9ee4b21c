"""The front-end on a real log: the first two minutes of the Intel Research Lab (CARMEN).

A 180 deg scanner with 1 deg beams, odometry only (no IMU, no GPS): the same default options
as the simulator's robots. Short relations of the Kümmerle et al. benchmark (between scans a
few seconds apart, mostly inside one submap or across one odometry constraint) score the
dead-reckoned chain of submaps; no loop closure is involved.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from agent.eval.relations import read_relations, relations_error
from agent.io.carmen import read_carmen
from agent.sensors import LaserScan
from agent.slam import LocalSlam, OdometryConstraint


@pytest.mark.slow
def test_intel_first_two_minutes(datasets) -> None:
    log = datasets / "carmen" / "intel.clf.gz"
    if not log.exists():
        pytest.fail(f"dataset file missing: {log}", pytrace=False)
    readings = read_carmen(log)
    first = next(readings)
    slam = LocalSlam("intel")
    slam.add(first)
    stamps, poses, constraints = [], [], 0
    for r in itertools.takewhile(lambda r: r.stamp - first.stamp < 120.0, readings):
        constraints += sum(isinstance(e, OdometryConstraint) for e in slam.add(r))
        if isinstance(r, LaserScan):
            stamps.append(r.stamp)
            poses.append(slam.chain_pose())
    assert slam.stats.scans > 500
    assert slam.stats.registered >= 0.95 * slam.stats.scans
    assert constraints >= 5
    rel = read_relations(datasets / "relations" / "intel.relations")
    res = relations_error(np.array(stamps), np.array(poses), rel)
    assert res.n >= 40
    # all matched relations in two minutes are short ones; Cartographer's whole-log figure
    # (with loop closure) is 0.023 m
    assert res.trans_mean < 0.03, res
    assert np.degrees(res.rot_mean) < 1.0, res
