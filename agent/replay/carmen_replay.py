"""Replay a CARMEN log as one robot or as N robots in unknown frames (consecutive segments).

Reading the log, cutting it and scoring the result are here; the mapping itself is
:class:`agent.replay.pipeline.ReplayPipeline`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from agent.eval.relations import RelationsResult, read_relations, relations_error
from agent.io.carmen import CarmenReport, read_carmen
from agent.io.split import split_log
from agent.replay.pipeline import ReplayPipeline, ReplayResult, RobotStream
from agent.replay.profile import ReplayProfile, load_profile
from agent.sensors import LaserScan, SensorReading


@dataclass
class CarmenReplay:
    result: ReplayResult
    report: CarmenReport
    data_s: float
    """Duration of the replayed data (first to last reading), seconds."""
    log_scans: int
    """Laser scans in the replayed part of the log (every one must get a pose)."""


def replay_carmen(path: str | Path, robots: int = 1, profile: ReplayProfile | str = "carmen",
                  duration: float | None = None, start: float = 0.0,
                  progress: Callable[[int, int], None] | None = None,
                  transform: Callable[[list[SensorReading]], list[SensorReading]] | None = None,
                  ) -> CarmenReplay:
    """Replay ``path`` (optionally only ``[start, start + duration)`` seconds of it).

    With ``robots > 1`` the log is cut into that many segments of equal duration that run side
    by side, each starting at (0, 0, 0) of its own frame; the matcher must join them.
    ``transform`` rewrites the readings read before they are replayed (e.g. a degraded variant,
    ``agent.io.degrade``; it must keep them in stamp order).
    ``progress(done, total)`` is called as scans are processed. Raises ValueError when the log
    has malformed lines (listed) or no laser scans.
    """
    if robots < 1:
        raise ValueError(f"replay: --robots must be >= 1, got {robots}")
    prof = load_profile(profile) if isinstance(profile, str) else profile
    report = CarmenReport()
    # stamp order: a slice stops reading at its end
    readings = time_window(read_carmen(path, report), start, duration)
    if not report.ok:
        raise ValueError(f"replay: {report.summary()}")
    if transform is not None and readings:
        readings = transform(readings)
    if not readings:
        raise ValueError(f"replay: {path} holds no readings (in the chosen time span)")
    result, data_s, total = run_readings(readings, path, robots, prof, progress)
    return CarmenReplay(result=result, report=report, data_s=float(data_s), log_scans=total)


def time_window(readings: Iterable[SensorReading], start: float, duration: float | None
                ) -> list[SensorReading]:
    """The readings of ``[first + start, first + start + duration)`` (all after ``start``
    without ``duration``), ``first`` being the first reading's stamp; stops reading at the
    window's end, so ``readings`` must come in stamp order."""
    out: list[SensorReading] = []
    first = None
    for r in readings:
        if first is None:
            first = r.stamp
        if duration is not None and r.stamp >= first + start + duration:
            break
        if r.stamp >= first + start:
            out.append(r)
    return out


def run_readings(readings: list[SensorReading], path: str | Path, robots: int,
                 profile: ReplayProfile, progress: Callable[[int, int], None] | None
                 ) -> tuple[ReplayResult, float, int]:
    """Map a recording's readings as one robot or ``robots`` side by side (consecutive
    segments, each in its own frame): the result, the data's duration and its laser scans.
    Raises ValueError when there is no scan."""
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
    return ReplayPipeline(profile).run(streams, progress=cb), float(data_s), total


def score(replay: CarmenReplay, relations_path: str | Path) -> RelationsResult:
    """Kümmerle relations error of the replayed trajectory."""
    rel = read_relations(relations_path)
    return relations_error(replay.result.stamps, replay.result.poses, rel)
