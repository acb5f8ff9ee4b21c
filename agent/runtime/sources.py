"""Sensor sources an agent can read from: one robot of the fleet simulator, or a CARMEN log.

Both yield ``agent.sensors`` readings in stamp order. The agent paces them against its clock
(a reading is processed once the clock passes its stamp), so the same source serves real time
and a simulated fleet running faster than real time.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

from agent.config import SensorsConfig
from agent.sensors import SensorReading

log = logging.getLogger(__name__)


def scenario_datum(scenario: str, seed: int = 0) -> tuple[float, float]:
    """The UTM datum a simulator scenario's GPS is relative to (for fleet configs)."""
    from agent.sim import load_scenario

    sc = load_scenario(scenario, seed=seed)
    return tuple(float(v) for v in sc.datum)  # type: ignore[return-value]


def simulated_robot(scenario: str, robot: str, seed: int = 0,
                    duration_s: float | None = None) -> Iterator[SensorReading]:
    """One robot's readings from the deterministic fleet simulator (the same readings a whole-
    fleet run gives it, so separate robot processes together replay one consistent world)."""
    from agent.sim import FleetSimulator, load_scenario

    sc = load_scenario(scenario, seed=seed)
    if robot not in sc.robot_names:
        raise ValueError(f"scenario {scenario!r} has no robot {robot!r} (has {sc.robot_names})")
    sim = FleetSimulator(sc, seed=seed, robots=[robot])
    yield from sim.readings(robot, duration_s)


def carmen_log(path: str) -> Iterator[SensorReading]:
    """Scans and odometry of a CARMEN log; malformed lines (with their line numbers) are
    logged when the log ends, and skipped, never fatal."""
    from agent.io.carmen import CarmenReport, read_carmen

    report = CarmenReport()
    yield from read_carmen(path, report)
    (log.info if report.ok else log.warning)("%s", report.summary())


def open_source(cfg: SensorsConfig) -> Iterator[SensorReading] | None:
    """The readings a host config names; None for an agent without sensors (the GCS)."""
    if cfg.source == "sim":
        assert cfg.scenario and cfg.robot
        return simulated_robot(cfg.scenario, cfg.robot, cfg.seed, cfg.duration_s)
    if cfg.source == "carmen":
        return carmen_log(str(cfg.path))
    return None
