"""Replay a corrected keyframe log (``carmen_corrected/``) with seeded odometry noise, as one
robot or as N robots in unknown frames, and score it against the corrected poses.

Reading and noise are :mod:`agent.io.corrected` / :mod:`agent.io.odometry_noise`; the mapping
is :class:`agent.replay.pipeline.ReplayPipeline`; the scores are
:mod:`agent.eval.keyframe_relations` (relations of keyframe pairs, aligned ATE) and
:mod:`agent.eval.closures` (wrong closures).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from agent.eval.closures import ClosureVerdicts, judge_with_poses
from agent.eval.keyframe_relations import KeyframePairs, aligned_ate, keyframe_pairs
from agent.eval.relations import RelationsResult, relations_error
from agent.eval.trajectory import AteResult
from agent.io.corrected import CorrectedLog, corrected_readings, read_corrected
from agent.io.odometry_noise import noisy_odometry
from agent.io.split import split_log
from agent.replay.pipeline import ReplayPipeline, ReplayResult, RobotStream
from agent.replay.profile import ReplayProfile, load_profile


@dataclass
class CorrectedReplay:
    result: ReplayResult
    log: CorrectedLog
    """The log as replayed (cut to ``scans`` when a slice was asked for)."""
    level: str
    seed: int
    data_s: float


@dataclass(frozen=True)
class CorrectedScore:
    relations: RelationsResult
    pairs: KeyframePairs
    ate: AteResult
    closures: ClosureVerdicts


def cut(log: CorrectedLog, scans: int | None) -> CorrectedLog:
    """The first ``scans`` keyframes of ``log`` (all when None)."""
    if scans is None or scans >= len(log.stamps):
        return log
    if scans < 2:
        raise ValueError(f"replay: need at least 2 scans, got {scans}")
    return replace(log, stamps=log.stamps[:scans], poses=log.poses[:scans],
                   ranges=log.ranges[:scans])


def corrected_streams(log: CorrectedLog, level: str, seed: int, robots: int = 1
                      ) -> list[RobotStream]:
    """The replay input: noisy odometry (``level``, ``seed``) and the scans, as one stream or
    cut into ``robots`` segments that run side by side in their own unknown frames."""
    if robots < 1:
        raise ValueError(f"replay: robots must be >= 1, got {robots}")
    readings = corrected_readings(log, noisy_odometry(log.poses, level, seed))
    if robots == 1:
        return [RobotStream("r1", readings)]
    segs = split_log(readings, robots, concurrent=True, prefix="r")
    return [RobotStream(s.robot, s.readings, s.stamp_offset) for s in segs]


def replay_corrected(path: str | Path | CorrectedLog, level: str = "moderate", seed: int = 0,
                     robots: int = 1, profile: ReplayProfile | str = "carmen",
                     scans: int | None = None,
                     progress: Callable[[int, int], None] | None = None) -> CorrectedReplay:
    """Replay a corrected log (a path, or one already read) with ``level`` noise and ``seed``;
    ``scans`` keeps only the first keyframes (a slice)."""
    log = path if isinstance(path, CorrectedLog) else read_corrected(path)
    log = cut(log, scans)
    prof = load_profile(profile) if isinstance(profile, str) else profile
    streams = corrected_streams(log, level, seed, robots)
    total = len(log.stamps)
    cb = None if progress is None else (lambda done: progress(done, total))
    result = ReplayPipeline(prof).run(streams, progress=cb)
    return CorrectedReplay(result=result, log=log, level=level, seed=seed, data_s=log.data_s)


def score_corrected(replay: CorrectedReplay) -> CorrectedScore:
    """Relations of keyframe pairs, aligned ATE and wrong closures against the corrected
    poses."""
    log, res = replay.log, replay.result
    pairs = keyframe_pairs(log.stamps, log.poses)
    rel = relations_error(res.stamps, res.poses, pairs.relations)
    ate = aligned_ate(res.stamps, res.poses, log.stamps, log.poses)
    closures = judge_with_poses(res, log.stamps, log.poses)
    if rel.n != len(pairs) or ate.n != len(log.stamps):
        raise ValueError(f"score: {len(log.stamps) - ate.n} scans without a pose")
    return CorrectedScore(relations=rel, pairs=pairs, ate=ate, closures=closures)
