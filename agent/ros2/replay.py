"""Replay a rosbag2 bag through the same pipeline as a CARMEN log (``agent.replay``).

The bag's readings (``agent.ros2.bags.read_bag``) go through
:class:`agent.replay.pipeline.ReplayPipeline` exactly as ``replay_carmen`` sends a log's,
so both paths are scored alike by ``agent.replay.carmen_replay.score``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agent.io.split import split_log
from agent.replay.pipeline import ReplayPipeline, ReplayResult, RobotStream
from agent.replay.profile import ReplayProfile, load_profile
from agent.ros2.bags import BagReport, BagTopics, read_bag
from agent.sensors import LaserScan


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
    readings = []
    first = None
    for r in read_bag(path, topics, report):
        if first is None:
            first = r.stamp
        if duration is not None and r.stamp >= first + start + duration:
            break
        if r.stamp >= first + start:
            readings.append(r)
    if not report.ok:
        raise ValueError(f"replay: {report.summary()}")
    total = sum(isinstance(r, LaserScan) for r in readings)
    if total == 0:
        raise ValueError(f"replay: no laser scans in {path} (in the chosen time span)")
    data_s = readings[-1].stamp - readings[0].stamp
    if robots == 1:
        streams = [RobotStream("r1", readings)]
    else:
        segs = split_log(readings, robots, concurrent=True, prefix="r")
        streams = [RobotStream(s.robot, s.readings, s.stamp_offset) for s in segs]
    cb = None if progress is None else (lambda done: progress(done, total))
    result = ReplayPipeline(prof).run(streams, progress=cb)
    return BagReplay(result=result, report=report, data_s=float(data_s), log_scans=total)


def is_bag(path: Path) -> bool:
    """Whether ``path`` looks like a rosbag2 folder (has ``metadata.yaml``)."""
    return path.is_dir() and (path / "metadata.yaml").is_file()
