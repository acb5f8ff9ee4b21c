"""Relations between keyframe pairs of a reference trajectory, chosen as Kümmerle et al. 2009
chose theirs, and the aligned ATE against it.

Kümmerle et al. score a SLAM result on relative poses between pairs of scans, not on absolute
poses (one wrong loop early on should not count on every later pose). Their relation files
(``../shared/datasets/relations/``) hold two kinds of pair: neighbours in time (Intel: 60 % of
them, 0.5-2 s apart, under 1 m) and loop pairs: scans close in space but far apart in time
(Intel: 40 %, more than 100 s apart, 0.7-1 m apart). Here, from a reference trajectory:

- **neighbour pairs**: each keyframe with the next ``neighbours`` ones;
- **loop pairs**: for each keyframe ``i``, the nearest later keyframe ``j`` within
  ``loop_radius_m`` whose view overlaps (headings within ``loop_max_turn_deg``) and that the
  robot reached only after travelling ``loop_min_path_m`` from ``i`` (a revisit, not the same
  pass); one per ``i`` so a robot standing still does not weigh more.

Deterministic: the same trajectory gives the same pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agent.eval.relations import Relations, match_stamps
from agent.eval.trajectory import AteResult, _result
from agent.geometry import relative, wrap_angle


@dataclass(frozen=True)
class PairOptions:
    neighbours: int = 1
    loop_radius_m: float = 1.0
    loop_max_turn_deg: float = 90.0
    loop_min_path_m: float = 10.0


@dataclass(frozen=True)
class KeyframePairs:
    i: NDArray[np.int64]
    j: NDArray[np.int64]
    loop: NDArray[np.bool_]
    """True for a loop pair, False for a neighbour pair."""
    relations: Relations
    """The same pairs as stamps and true relative poses (for ``relations_error``)."""

    def __len__(self) -> int:
        return len(self.i)

    @property
    def loops(self) -> int:
        return int(self.loop.sum())


def keyframe_pairs(stamps: NDArray, poses: NDArray, options: PairOptions | None = None
                   ) -> KeyframePairs:
    """Neighbour and loop pairs (module docstring) of a reference trajectory ``poses`` (N, 3)
    at ``stamps`` (N,), in keyframe order."""
    o = options or PairOptions()
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    n = len(poses)
    if len(stamps) != n:
        raise ValueError(f"keyframe_pairs: {len(stamps)} stamps but {n} poses")
    ii, jj = [], []
    for k in range(1, o.neighbours + 1):
        ii.append(np.arange(n - k))
        jj.append(np.arange(k, n))
    ni = np.concatenate(ii) if ii else np.zeros(0, dtype=np.int64)
    nj = np.concatenate(jj) if jj else np.zeros(0, dtype=np.int64)
    li, lj = _loop_pairs(poses, o)
    i = np.concatenate([ni, li]).astype(np.int64)
    j = np.concatenate([nj, lj]).astype(np.int64)
    loop = np.concatenate([np.zeros(len(ni), bool), np.ones(len(li), bool)])
    rel = Relations(t1=stamps[i], t2=stamps[j], delta=relative(poses[i], poses[j]))
    return KeyframePairs(i=i, j=j, loop=loop, relations=rel)


def _loop_pairs(poses: NDArray, o: PairOptions) -> tuple[NDArray, NDArray]:
    if len(poses) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    path = np.concatenate([[0.0], np.cumsum(step)])
    pairs = cKDTree(poses[:, :2]).query_pairs(o.loop_radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a, b = np.sort(pairs, axis=1).T
    turn = np.abs(wrap_angle(poses[b, 2] - poses[a, 2]))
    ok = (path[b] - path[a] >= o.loop_min_path_m) & (turn <= np.radians(o.loop_max_turn_deg))
    a, b = a[ok], b[ok]
    dist = np.hypot(*(poses[b, :2] - poses[a, :2]).T)
    order = np.lexsort((b, dist, a))       # per i: nearest first, ties by the earlier j
    a, b = a[order], b[order]
    first = np.concatenate([[True], a[1:] != a[:-1]]) if len(a) else np.zeros(0, bool)
    return a[first], b[first]


def aligned_ate(stamps: NDArray, poses: NDArray, ref_stamps: NDArray, ref_poses: NDArray,
                tolerance: float = 1e-3) -> AteResult:
    """ATE of estimated ``poses`` at ``stamps`` against the reference after the one rigid
    SE(2) alignment that fits best (a map without GPS has no frame of its own). Estimated scans
    are matched to reference stamps within ``tolerance`` s; ValueError if none match."""
    stamps = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    ref_stamps = np.asarray(ref_stamps, dtype=np.float64)
    order = np.argsort(ref_stamps, kind="stable")
    k = match_stamps(ref_stamps[order], stamps, tolerance)
    ok = k >= 0
    if not ok.any():
        raise ValueError("aligned_ate: no estimated stamp matches a reference stamp")
    ref = np.asarray(ref_poses, dtype=np.float64).reshape(-1, 3)[order][k[ok]]
    return _result(poses[ok], ref, align=True)
