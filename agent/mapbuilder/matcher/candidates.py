"""Which submap pairs to try matching this cycle (paper III-D-3, first paragraph).

- On a robot: its current and most recent submaps against other submaps whose optimised
  footprints are nearby, nearest first.
- On the GCS: any pair whose optimised footprints overlap, not yet joined by a constraint, least
  recently tried first (then most overlapping), so every pair gets its turn.
- A robot leaves out a pair whose one submap is already joined by a loop closure to a close
  neighbour (in sequence) of the other (it would say nearly the same again, one more message
  on its radio), and a submap of its own that has two loop closures. The GCS does not: its
  closures are what outvote a robot's wrong one (docs/matcher.md).

Both feed :class:`agent.mapbuilder.matcher.cycle.MatchingCycle`, which spends a per-cycle time
budget on them. Footprints are the world-frame bounding boxes of each submap's known cells, so
the selection costs nothing like a match.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.pair_cache import PairCache
from agent.mapbuilder.matcher.spatial import _overlap
from protocol.submap import UNKNOWN, Submap, SubmapId


@dataclass(frozen=True)
class Footprint:
    """World-frame axis-aligned box ``(xmin, ymin, xmax, ymax)`` of a submap's known cells."""

    box: tuple[float, float, float, float]

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.box
        return max(x1 - x0, 0.0) * max(y1 - y0, 0.0)

    @property
    def center(self) -> NDArray[np.float64]:
        x0, y0, x1, y1 = self.box
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    def overlap(self, other: Footprint) -> float:
        """Intersection area over the smaller area (1 = one box inside the other)."""
        ax0, ay0, ax1, ay1 = self.box
        bx0, by0, bx1, by1 = other.box
        w = min(ax1, bx1) - max(ax0, bx0)
        h = min(ay1, by1) - max(ay0, by0)
        if w <= 0 or h <= 0:
            return 0.0
        small = min(self.area, other.area)
        return float(w * h / small) if small > 0 else 0.0


def local_known_box(submap: Submap) -> tuple[float, float, float, float]:
    """Local-frame box of the cells that are not UNKNOWN (the whole grid if none are)."""
    known = submap.occupancy != UNKNOWN
    rows = np.flatnonzero(known.any(axis=1))
    cols = np.flatnonzero(known.any(axis=0))
    x0, y0 = submap.origin
    r = submap.resolution
    if rows.size == 0:
        h, w = submap.shape
        return x0, y0, x0 + w * r, y0 + h * r
    return (x0 + cols[0] * r, y0 + rows[0] * r, x0 + (cols[-1] + 1) * r, y0 + (rows[-1] + 1) * r)


def footprint(local_box: tuple[float, float, float, float], pose: NDArray) -> Footprint:
    """The world box of a local box moved by ``pose``."""
    x0, y0, x1, y1 = local_box
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    wx = pose[0] + c * corners[:, 0] - s * corners[:, 1]
    wy = pose[1] + s * corners[:, 0] + c * corners[:, 1]
    return Footprint((float(wx.min()), float(wy.min()), float(wx.max()), float(wy.max())))


@dataclass(frozen=True)
class CandidateOptions:
    recent: int = 3  # robot side: the current submap and this many before it
    min_overlap: float = 0.3  # footprint overlap (of the smaller box) to be worth a try
    exclude_neighbours: int = 2  # same robot: skip submaps this close in sequence (odometry)
    retry_after_s: float = 30.0  # GCS: a tried pair waits this long before another try
    # robot side: once a submap of mine is joined to another robot's submap (or a distant one
    # of mine), that submap's neighbours within this many in sequence are not tried against it
    # (nearly the same information, and each loop closure is a message on the radio)
    covered_neighbours: int = 2
    # robot side: a submap of mine with this many loop closures is not tried again (the GCS
    # goes on trying every overlapping pair; a robot's own search is for its local map)
    robot_closures: int = 2


Pair = tuple[SubmapId, SubmapId]  # (target, source)


def _pairkey(a: Hashable, b: Hashable) -> frozenset:
    return frozenset((a, b))


def near_any(key: SubmapId, others: Iterable[SubmapId], n: int) -> bool:
    """Whether ``key`` is within ``n`` in sequence of one of ``others`` of its robot (a loop
    closure to one of them says nearly what one to ``key`` would)."""
    return any(o.robot == key.robot and abs(o.seq - key.seq) <= n for o in others)


class CandidateSelector:
    """Remembers when each pair was last tried; proposes the pairs to try next.

    The GCS policy keeps its overlapping pairs between calls (:class:`PairCache`) and works on
    integer ids it gives each submap on first sight, so a pass over thousands of footprints is
    array work plus a lookup of what changed."""

    def __init__(self, options: CandidateOptions | None = None) -> None:
        self.options = options or CandidateOptions()
        self._ids: dict[SubmapId, int] = {}
        self._keys: list[SubmapId] = []
        self._robots: dict[str, int] = {}
        self._robot = np.zeros(0, dtype=np.int64)  # robot number of each id
        self._seq = np.zeros(0, dtype=np.int64)
        self._tried: dict[int, float] = {}  # when each pair was last tried, by pair code
        self._pairs = PairCache()
        self._recent: list[tuple[list, NDArray[np.int64]]] = []  # the last two ids_of calls

    def _id(self, key: SubmapId) -> int:
        n = self._ids.get(key)
        if n is None:
            n = self._ids[key] = len(self._keys)
            self._keys.append(key)
            r = self._robots.setdefault(key.robot, len(self._robots))
            if n >= len(self._seq):
                self._seq = np.concatenate([self._seq, np.zeros(n + 64, dtype=np.int64)])
                self._robot = np.concatenate([self._robot, np.zeros(n + 64, dtype=np.int64)])
            self._seq[n], self._robot[n] = key.seq, r
        return n

    def ids_of(self, keys: Sequence[SubmapId]) -> NDArray[np.int64]:
        """The selector's integer id of each key (given on first sight); a list that extends
        one asked about before (the graph's nodes, the submap table: both only grow) costs a
        comparison and the new keys' lookups."""
        keys = list(keys)
        get = self._ids.get
        for known, ids in self._recent:
            n0 = len(known)
            if len(keys) >= n0 and keys[:n0] == known:
                new = [n if (n := get(k)) is not None else self._id(k) for k in keys[n0:]]
                out = np.concatenate([ids, np.array(new, dtype=np.int64)])
                break
        else:
            out = np.array([n if (n := get(k)) is not None else self._id(k) for k in keys],
                           dtype=np.int64)
        self._recent = [(keys, out), *self._recent[:1]]
        return out

    @staticmethod
    def _code(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
        """One integer per unordered pair of ids."""
        return np.minimum(a, b) * (1 << 31) + np.maximum(a, b)

    def mark_tried(self, pair: Pair, now: float) -> None:
        a, b = self._id(pair[0]), self._id(pair[1])
        self._tried[int(self._code(np.int64(a), np.int64(b)))] = now

    def tried_at(self, a: SubmapId, b: SubmapId) -> float | None:
        """When the pair ``{a, b}`` was last tried (None: never)."""
        ia, ib = self._ids.get(a), self._ids.get(b)
        if ia is None or ib is None:
            return None
        return self._tried.get(int(self._code(np.int64(ia), np.int64(ib))))

    def tried(self) -> Iterator[tuple[Pair, float]]:
        """Every pair tried, ``(lower id, higher id)`` order, with when it was last tried."""
        for code, t in self._tried.items():
            yield (self._keys[code >> 31], self._keys[code & ((1 << 31) - 1)]), t

    def _eligible(self, a: SubmapId, b: SubmapId, joined: set[frozenset]) -> bool:
        if a == b or _pairkey(a, b) in joined:
            return False
        return not (a.robot == b.robot and abs(a.seq - b.seq) <= self.options.exclude_neighbours)

    def closures(self, robot: str, joined: Iterable[frozenset]
                 ) -> dict[SubmapId, list[SubmapId]]:
        """For each submap of ``robot`` joined other than by its own odometry chain, the
        submaps it is joined to (one pass over ``joined``)."""
        out: dict[SubmapId, list[SubmapId]] = {}
        for p in joined:
            if len(p) != 2:
                continue
            a, b = p
            if self._eligible(a, b, set()):
                for mine, other in ((a, b), (b, a)):
                    if mine.robot == robot:
                        out.setdefault(mine, []).append(other)
        return out

    def is_covered(self, other: SubmapId, covered: Iterable[SubmapId]) -> bool:
        """Whether ``other`` is within ``covered_neighbours`` in sequence of one of ``covered``
        (the submaps its partner is already joined to)."""
        return near_any(other, covered, self.options.covered_neighbours)

    def robot_candidates(self, robot: str, footprints: Mapping[SubmapId, Footprint],
                         joined: Iterable[frozenset] = (),
                         closures: Mapping[SubmapId, list[SubmapId]] | None = None
                         ) -> list[Pair]:
        """``(other, mine)`` pairs: my current and recent submaps against overlapping others,
        most overlapping first; an other within ``covered_neighbours`` of a submap mine is
        already joined to is left out, and so is a submap of mine with ``robot_closures``
        loop closures (``closures``: :meth:`closures` of ``joined``, when the caller has it)."""
        jset = set(joined)
        if closures is None:
            closures = self.closures(robot, jset)
        mine = sorted((k for k in footprints if k.robot == robot), key=lambda k: k.seq)
        mine = mine[-(self.options.recent + 1):]
        scored = []
        for m in mine:
            covered = closures.get(m, ())
            if len(covered) >= self.options.robot_closures:
                continue
            for other, fp in footprints.items():
                if not self._eligible(other, m, jset) or self.is_covered(other, covered):
                    continue
                ov = footprints[m].overlap(fp)
                if ov >= self.options.min_overlap:
                    scored.append((-ov, other, m))
        scored.sort(key=lambda t: t[0])
        return [(o, m) for _, o, m in scored]

    def gcs_candidates(self, footprints: Mapping[SubmapId, Footprint],
                       joined: Iterable[frozenset] = (), now: float = 0.0) -> list[Pair]:
        """Overlapping, not yet joined pairs: never tried first, then least recently tried."""
        keys = list(footprints)
        boxes = np.array([footprints[k].box for k in keys], dtype=np.float64).reshape(-1, 4)
        pairs = [tuple(p) for p in joined if len(p) == 2]
        edges = (self.ids_of([p[0] for p in pairs]), self.ids_of([p[1] for p in pairs]))
        return list(self.gcs_pairs(keys, boxes, now, edges))

    def gcs_pairs(self, keys: Sequence[SubmapId], boxes: NDArray[np.float64], now: float,
                  edges: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
                  ) -> Iterator[Pair]:
        """:meth:`gcs_candidates` for footprints given as ``keys`` and their world boxes
        ``(n, 4)``, with the joined pairs as two arrays of ids (:meth:`ids_of`), yielded in
        order as they are consumed (a pass tries a few dozen of thousands)."""
        if len(keys) == 0:
            return iter(())
        ids = self.ids_of(keys)
        box = np.zeros((len(self._keys), 4))
        box[ids] = boxes
        a, b = self._pairs.pairs(ids, boxes)
        ov = _overlap(box, a, b)
        ok = ov >= self.options.min_overlap
        a, b, ov = a[ok], b[ok], ov[ok]
        ok = ~((self._robot[a] == self._robot[b])
               & (np.abs(self._seq[a] - self._seq[b]) <= self.options.exclude_neighbours))
        code = self._code(a, b)
        if edges is not None and len(edges[0]):
            ok &= ~np.isin(code, self._code(*edges))
        a, b, ov, code = a[ok], b[ok], ov[ok], code[ok]
        last = np.full(len(a), -np.inf)
        if self._tried and len(a):
            tc = np.fromiter(self._tried.keys(), dtype=np.int64, count=len(self._tried))
            tt = np.fromiter(self._tried.values(), dtype=np.float64, count=len(self._tried))
            order = np.argsort(tc)
            tc, tt = tc[order], tt[order]
            at = np.minimum(np.searchsorted(tc, code), len(tc) - 1)
            hit = tc[at] == code
            last[hit] = tt[at[hit]]
        due = ~(now - last < self.options.retry_after_s)
        a, b, ov, last = a[due], b[due], ov[due], last[due]
        # the older (sorted first) submap of a pair is its target; ties in (last, overlap)
        # fall to the sorted order of (target, source), as a sorted key list gives
        robots = sorted(self._robots)
        robot_rank = np.empty(len(robots), dtype=np.int64)
        robot_rank[[self._robots[r] for r in robots]] = np.arange(len(robots))
        rank = np.empty(len(self._keys), dtype=np.int64)
        rank[np.lexsort((self._seq[: len(self._keys)],
                         robot_rank[self._robot[: len(self._keys)]]))] = np.arange(len(rank))
        first = rank[a] < rank[b]
        t, s = np.where(first, a, b), np.where(first, b, a)
        order = np.lexsort((rank[s], rank[t], -ov, last))
        return self._yield(t[order], s[order])

    def _yield(self, t: NDArray[np.int64], s: NDArray[np.int64]) -> Iterator[Pair]:
        keys = self._keys
        for k in range(0, len(t), 64):
            for i, j in zip(t[k:k + 64].tolist(), s[k:k + 64].tolist(), strict=True):
                yield keys[i], keys[j]
