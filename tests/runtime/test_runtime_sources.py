"""The sensor sources a host config can name: one simulated robot, or a CARMEN log."""

from __future__ import annotations

from itertools import islice
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from agent.config import SensorsConfig
from agent.runtime.sources import open_source
from agent.sensors import GpsFix, LaserScan, Odometry


def test_simulated_robot_yields_its_readings_in_stamp_order() -> None:
    src = open_source(SensorsConfig(source="sim", scenario="small", robot="r2", duration_s=3.0))
    readings = list(src)
    stamps = np.array([r.stamp for r in readings])
    assert len(readings) > 50 and np.all(np.diff(stamps) >= 0) and stamps[-1] <= 3.0
    kinds = {type(r) for r in readings}
    assert {LaserScan, Odometry, GpsFix} <= kinds


def test_carmen_log_source(datasets: Path) -> None:
    src = open_source(SensorsConfig(source="carmen", path=datasets / "carmen" / "intel.clf.gz"))
    first = list(islice(src, 200))
    assert {type(r) for r in first} == {LaserScan, Odometry}
    assert all(b.stamp >= a.stamp for a, b in zip(first, first[1:], strict=False))


def test_gcs_has_no_source() -> None:
    assert open_source(SensorsConfig()) is None


def test_real_sensors_run_the_carmen_front_end_and_the_simulator_its_own() -> None:
    sim = SensorsConfig(source="sim", scenario="small", robot="r2")
    assert sim.front_end_profile() == "default"
    assert SensorsConfig(source="ros2").front_end_profile() == "carmen"
    assert SensorsConfig(source="carmen", path="x.clf").front_end_profile() == "carmen"
    assert SensorsConfig(source="ros2", profile="default").front_end_profile() == "default"
    with pytest.raises(ValidationError, match="profile"):
        SensorsConfig(source="ros2", profile="intel")
