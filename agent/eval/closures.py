"""Judging a replay's accepted loop closures (match constraints) against a reference.

A match constraint ``z`` says where the source submap's frame lies in the target submap's
frame. Its reference is built from the replay's own record of where each scan sits in its
submap (``ReplayResult.local_poses``, the front-end's estimate) and a reference for the scans:

- **reference poses** (corrected logs): a submap's true frame is the true pose of one of its
  scans composed with the inverse of that scan's pose in the submap; the scan nearest the
  submap's origin is used (the shortest lever for the front-end's own error).
- **relations** (raw logs): a relation (t1, t2, delta) with t1 a scan of the target and t2 a
  scan of the source (or the other way round) gives ``local(t1) (+) delta (+) local(t2)^-1``;
  over several such relations the median error is taken. A closure that no relation spans is
  judged against reference poses when there are some (the raw Intel and ACES logs: the
  corrected keyframes of the same run, placed on its clock by
  ``agent.io.corrected.clock_offset``), else counted as unjudged.

A closure is wrong when its error exceeds ``wrong_m`` or ``wrong_deg`` (0.3 m / 3 deg, the
issue's bound: a correct match is a few centimetres and tenths of a degree off).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from agent.eval.relations import Relations, match_stamps
from agent.geometry import compose, inverse, relative

if TYPE_CHECKING:
    from agent.replay.pipeline import ReplayResult


@dataclass(frozen=True)
class ClosureOptions:
    wrong_m: float = 0.3
    wrong_deg: float = 3.0
    tolerance_s: float = 1e-3


@dataclass(frozen=True)
class ClosureVerdicts:
    accepted: int
    """Match constraints in the final graph (within and across robots)."""
    judged: int
    wrong: int
    trans_err: NDArray[np.float64]
    """(judged,) translational error of each judged closure (m)."""
    rot_err: NDArray[np.float64]
    """(judged,) rotational error (rad)."""
    by_relations: NDArray[np.bool_] | None = None
    """(judged,) True where the relations judged the closure, False where reference poses did."""

    @property
    def unjudged(self) -> int:
        return self.accepted - self.judged

    def wrong_mask(self, o: ClosureOptions | None = None) -> NDArray[np.bool_]:
        o = o or ClosureOptions()
        return (self.trans_err > o.wrong_m) | (self.rot_err > np.radians(o.wrong_deg))

    def split(self) -> dict[str, int]:
        """Judged and wrong closures by what judged them (relations / reference poses)."""
        rel = self.by_relations if self.by_relations is not None else \
            np.zeros(self.judged, bool)
        wrong = self.wrong_mask()
        return {"judged_relations": int(rel.sum()), "wrong_relations": int((wrong & rel).sum()),
                "judged_poses": int((~rel).sum()), "wrong_poses": int((wrong & ~rel).sum())}


def _matches(result: ReplayResult):
    return [e for e in result.graph.edges() if e.kind == "match" and e.key_j is not None]


def _verdicts(errors: list[NDArray | None], o: ClosureOptions,
              by_relations: list[bool] | None = None) -> ClosureVerdicts:
    judged = [e for e in errors if e is not None]
    rel = None if by_relations is None else np.array(
        [b for b, e in zip(by_relations, errors, strict=True) if e is not None], dtype=bool)
    err = np.array(judged, dtype=np.float64).reshape(-1, 3)
    t = np.hypot(err[:, 0], err[:, 1])
    r = np.abs(err[:, 2])
    wrong = int(((t > o.wrong_m) | (r > np.radians(o.wrong_deg))).sum())
    return ClosureVerdicts(accepted=len(errors), judged=len(judged), wrong=wrong, trans_err=t,
                           rot_err=r, by_relations=rel)


def judge_closures(result: ReplayResult, relations: Relations | None = None,
                   ref_stamps: NDArray | None = None, ref_poses: NDArray | None = None,
                   options: ClosureOptions | None = None) -> ClosureVerdicts:
    """Judge every accepted closure: against the relations that span its two submaps where
    there are some, otherwise against reference scan poses (``ref_stamps``, ``ref_poses``)
    where both submaps hold a scan at a reference stamp; else it stays unjudged."""
    o = options or ClosureOptions()
    edges = _matches(result)
    errors: list[NDArray | None] = [None] * len(edges)
    if relations is not None:
        errors = _relation_errors(result, relations, edges, o)
    by_relations = [e is not None for e in errors]
    if ref_stamps is not None and ref_poses is not None:
        frames = submap_frames(result, ref_stamps, ref_poses, o.tolerance_s)
        for k, e in enumerate(edges):
            a, b = frames.get(e.key_i), frames.get(e.key_j)
            if errors[k] is None and a is not None and b is not None:
                errors[k] = relative(relative(a, b), e.z)
    return _verdicts(errors, o, by_relations)


def judge_with_poses(result: ReplayResult, ref_stamps: NDArray, ref_poses: NDArray,
                     options: ClosureOptions | None = None) -> ClosureVerdicts:
    """Judge every accepted closure against reference scan poses (corrected logs)."""
    return judge_closures(result, None, ref_stamps, ref_poses, options)


def judge_with_relations(result: ReplayResult, relations: Relations,
                         options: ClosureOptions | None = None) -> ClosureVerdicts:
    """Judge every accepted closure against the relations that span its two submaps."""
    return judge_closures(result, relations, None, None, options)


def submap_frames(result: ReplayResult, ref_stamps: NDArray, ref_poses: NDArray,
                  tolerance_s: float = 1e-3) -> dict:
    """The reference pose of each submap's frame (see the module docstring)."""
    if result.local_poses is None:
        raise ValueError("submap_frames: the replay result has no local poses")
    ref_stamps = np.asarray(ref_stamps, dtype=np.float64)
    ref_poses = np.asarray(ref_poses, dtype=np.float64).reshape(-1, 3)
    order = np.argsort(ref_stamps, kind="stable")
    k = match_stamps(ref_stamps[order], result.stamps, tolerance_s)
    lever = np.hypot(result.local_poses[:, 0], result.local_poses[:, 1])
    best: dict = {}
    for s, (sid, kk) in enumerate(zip(result.scan_submaps, k, strict=True)):
        if kk >= 0 and (sid not in best or lever[s] < lever[best[sid][0]]):
            best[sid] = (s, int(order[kk]))
    return {sid: compose(ref_poses[r], inverse(result.local_poses[s]))
            for sid, (s, r) in best.items()}


def _relation_errors(result: ReplayResult, relations: Relations, edges: list,
                     o: ClosureOptions) -> list[NDArray | None]:
    if result.local_poses is None:
        raise ValueError("judge_closures: the replay result has no local poses")
    order = np.argsort(result.stamps, kind="stable")
    st = result.stamps[order]
    s1 = match_stamps(st, relations.t1, o.tolerance_s)
    s2 = match_stamps(st, relations.t2, o.tolerance_s)
    ok = (s1 >= 0) & (s2 >= 0)
    i1, i2 = order[s1[ok]], order[s2[ok]]
    delta = relations.delta[ok]
    sub = result.scan_submaps
    local = result.local_poses
    by_pair: dict = {}
    for r, (a, b) in enumerate(zip(i1.tolist(), i2.tolist(), strict=True)):
        by_pair.setdefault((sub[a], sub[b]), []).append(r)
    errors: list[NDArray | None] = []
    for e in edges:
        cands = []
        for r in by_pair.get((e.key_i, e.key_j), []):   # t1 in target, t2 in source
            cands.append(compose(compose(local[i1[r]], delta[r]), inverse(local[i2[r]])))
        for r in by_pair.get((e.key_j, e.key_i), []):   # t1 in source, t2 in target
            cands.append(inverse(compose(compose(local[i1[r]], delta[r]),
                                         inverse(local[i2[r]]))))
        if not cands:
            errors.append(None)
            continue
        err = relative(np.array(cands), e.z)
        t = np.hypot(err[:, 0], err[:, 1])
        errors.append(err[int(np.argsort(t)[len(t) // 2])])   # the median by translation
    return errors
