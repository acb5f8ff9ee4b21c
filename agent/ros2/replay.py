"""Replay a rosbag2 bag through the same pipeline as a CARMEN log (``agent.replay``).

The bag's readings (``agent.ros2.bags.read_bag``) go through
:class:`agent.replay.pipeline.ReplayPipeline` exactly as ``replay_carmen`` sends a log's,
so both paths are scored alike by ``agent.replay.carmen_replay.score``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agent.replay.carmen_replay import run_readings, time_window
from agent.replay.pipeline import ReplayResult
from agent.replay.profile import ReplayProfile, load_profile
from agent.ros2.bags import BagReport, BagTopics, read_bag


@dataclass
class BagReplay:
    result: ReplayResult
    report: BagReport
    data_s: float
    log_scans: int


def replay_bag(path: str | Path, topics: BagTopics | None = None, robots: int = 1,
               profile: ReplayProfile | str = "carmen", duration: float | None = None,
               start: float = 0.0, progress: Callable[[int, int], None] | None = None
               ) -> BagReplay:
    """Replay the bag folder ``path`` (optionally only ``[start, start + duration)`` seconds);
    arguments as ``replay_carmen``'s. Raises ValueError on an unreadable bag, bad messages
    (listed), or no scans."""
    if robots < 1:
        raise ValueError(f"replay: --robots must be >= 1, got {robots}")
    prof = load_profile(profile) if isinstance(profile, str) else profile
    report = BagReport()
    readings = time_window(read_bag(path, topics, report), start, duration)
    if not report.ok:
        raise ValueError(f"replay: {report.summary()}")
    result, data_s, total = run_readings(readings, path, robots, prof, progress)
    return BagReplay(result=result, report=report, data_s=float(data_s), log_scans=total)


def is_bag(path: Path) -> bool:
    """Whether ``path`` looks like a rosbag2 folder (has ``metadata.yaml``)."""
    return path.is_dir() and (path / "metadata.yaml").is_file()
