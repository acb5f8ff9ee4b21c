"""The mapbuilder cycle (1 Hz by default): optimise, then match in the time left, then maybe
rebuild the global map.

One step of it, :meth:`MapbuilderCycle.step`, is plain computation on the agent's
:class:`FleetGraph`; the agent calls it from its asyncio loop and persists and publishes what it
returns (new match constraints, the master's lockdowns). Keeping I/O out makes the cycle testable
on its own and keeps its timings honest: they are exactly the optimiser's, matcher's and
builder's.

Who matches what: each loop closure between submaps ``a`` and ``b`` is searched by exactly one
agent, the robot that owns the newer of the two (the later-opened submap; ties broken by id),
so no two agents add the same measurement twice and a robot cut off from the fleet still closes
loops on its own submaps. The match is filed as ``target -> source`` with the older submap as
target (the constraint id is deterministic, see ``protocol.messages.constraint_id``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import relative, transform_points
from agent.runtime.fleet_graph import FleetGraph, Relative
from agent.submap import Submap, SubmapId
from gcs_master.lockdown import LockdownPolicy

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CycleOptions:
    """How a cycle spends its time.

    - ``budget_s``: wall seconds one step may take in all (optimiser first, matcher after).
    - ``match_radius_m``: submaps whose centres are estimated closer than this are candidates.
    - ``max_matches_per_cycle``: at most this many matcher searches per step.
    - ``targets_per_source``: each submap is searched against this many nearest candidates.
    - ``min_seq_gap``: two submaps of one robot this close in sequence are already tied by
      odometry and are not matched.
    """

    budget_s: float = 0.5
    match_radius_m: float = 6.0
    max_matches_per_cycle: int = 1
    targets_per_source: int = 2
    min_seq_gap: int = 3
    matcher: bool = True
    matcher_duty: float = 0.2
    """Largest fraction of wall time the matcher may use (the agent enforces it): searches
    are expensive on a CPU rasteriser, and the front-end and transport must keep up."""


@dataclass(slots=True)
class CycleResult:
    """What one step did and how long each part took (wall seconds)."""

    optimize_s: float = 0.0
    match_s: float = 0.0
    build_s: float = 0.0
    iterations: int = 0
    optimized: bool = False
    matches_tried: int = 0
    matches: list[tuple[SubmapId, SubmapId, np.ndarray, np.ndarray, float]] = field(
        default_factory=list)
    """New loop closures ``(target, source, z, information, score)``."""
    lockdowns: list[tuple[SubmapId, np.ndarray, int]] = field(default_factory=list)


def submap_centre(submap: Submap) -> np.ndarray:
    x0, y0, x1, y1 = submap.extent()
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2])


class MapbuilderCycle:
    """Optimise the fleet graph, propose and run matches, and (master) choose lockdowns."""

    def __init__(self, graph: FleetGraph, me: str, options: CycleOptions | None = None,
                 lockdown_policy: LockdownPolicy | None = None) -> None:
        from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions

        self.graph = graph
        self.me = me
        self.options = options or CycleOptions()
        self.policy = lockdown_policy
        self.optimizer = SpaOptimizer(SpaOptions())
        self._optimized_version = -1
        self._tried: set[tuple[SubmapId, SubmapId]] = set()
        self._matcher = None
        self._matcher_failed = False

    # --- matcher ----------------------------------------------------------------------------

    def _get_matcher(self):
        if self._matcher is None and not self._matcher_failed:
            try:
                from agent.mapbuilder.matcher import MatcherOptions
                from agent.mapbuilder.matcher.matcher import SubmapMatcher

                self._matcher = SubmapMatcher(MatcherOptions())
            except ImportError as err:  # matcher not installed in this tree yet
                log.warning("matcher unavailable (%s); no loop closures", err)
                self._matcher_failed = True
        return self._matcher

    def candidates(self) -> list[tuple[SubmapId, SubmapId]]:
        """Pairs ``(target, source)`` this agent should search, nearest first.

        Only closed submaps (their grids are final), only pairs not tried before, and only
        pairs whose newer submap this agent owns.
        """
        poses = self.graph.poses()
        closed = [sid for sid, sm in self.graph.submaps.items() if sm.closed and sid in poses]
        mine = [sid for sid in closed if sid.robot == self.me]
        if not mine or len(closed) < 2:
            return []
        centres = np.array([transform_points(poses[s], submap_centre(self.graph.submaps[s])[None])
                            [0] for s in closed])
        order = {s: (self.graph.submaps[s].stamp, s) for s in closed}
        index = {s: i for i, s in enumerate(closed)}
        out: list[tuple[float, SubmapId, SubmapId]] = []
        for src in mine:
            d = np.hypot(*(centres - centres[index[src]]).T)
            for k in np.flatnonzero(d < self.options.match_radius_m):
                tgt = closed[k]
                if tgt == src or order[tgt] >= order[src]:
                    continue
                if tgt.robot == src.robot and abs(tgt.seq - src.seq) < self.options.min_seq_gap:
                    continue
                if (tgt, src) in self._tried:
                    continue
                out.append((float(d[k]), tgt, src))
        out.sort(key=lambda t: t[0])
        return [(t, s) for _, t, s in out]

    def next_jobs(self, limit: int | None = None) -> list[tuple[Submap, Submap, np.ndarray]]:
        """Up to ``limit`` searches ``(source, target, prior)`` to run next, marked as tried.

        Each source submap is searched against its ``targets_per_source`` nearest candidates
        only: the nearest overlap most, and a loop closed once needs no second proof.
        """
        if self._get_matcher() is None:
            return []
        poses = self.graph.poses()
        jobs = []
        per_source: dict[SubmapId, int] = {}
        for tgt, src in self.candidates():
            if len(jobs) >= (limit or self.options.max_matches_per_cycle):
                break
            if per_source.get(src, 0) >= self.options.targets_per_source:
                self._tried.add((tgt, src))  # farther candidates of a matched source: skip
                continue
            per_source[src] = per_source.get(src, 0) + 1
            self._tried.add((tgt, src))
            jobs.append((self.graph.submaps[src], self.graph.submaps[tgt],
                         relative(poses[tgt], poses[src])))
        return jobs

    def run_job(self, source: Submap, target: Submap, prior: np.ndarray
                ) -> tuple[SubmapId, SubmapId, np.ndarray, np.ndarray, float] | None:
        """One matcher search (pure; safe to run in a worker thread). Returns the loop closure
        ``(target, source, z, information, score)`` when the matcher proposes it."""
        try:
            res = self._get_matcher().match(source, target, prior)
        except ValueError as err:  # e.g. too few occupied cells to align
            log.debug("match %s -> %s skipped: %s", target.id, source.id, err)
            return None
        if not res.proposed:
            return None
        return (target.id, source.id, np.asarray(res.pose, dtype=np.float64),
                np.asarray(res.information, dtype=np.float64), float(res.score))

    def _match(self, deadline: float, result: CycleResult) -> None:
        for source, target, prior in self.next_jobs():
            if time.perf_counter() >= deadline:
                break
            t0 = time.perf_counter()
            found = self.run_job(source, target, prior)
            result.match_s += time.perf_counter() - t0
            result.matches_tried += 1
            if found is not None:
                result.matches.append(found)

    # --- one step ---------------------------------------------------------------------------

    def step(self, now: float, match: bool = True) -> CycleResult:
        """Optimise if the graph changed, choose lockdowns (master), then (``match``) run
        matcher searches inline until the budget is spent. The agent passes ``match=False``
        and runs :meth:`next_jobs` / :meth:`run_job` in a worker thread instead, so that a
        long search never stalls its event loop."""
        result = CycleResult()
        start = time.perf_counter()
        deadline = start + self.options.budget_s
        if self.graph.version != self._optimized_version and len(self.graph.graph) > 0:
            res = self.optimizer.optimize(self.graph.graph)
            result.optimize_s = time.perf_counter() - start
            result.iterations = int(res.iterations)
            result.optimized = True
            self._optimized_version = self.graph.version
        if self.policy is not None:
            result.lockdowns = self.policy.select(self.graph.poses())
        if self.options.matcher and match:
            self._match(deadline, result)
        return result

    def add_matches(self, result: CycleResult) -> list[Relative]:
        """The relative edges for the matches of ``result`` (the agent applies them after
        persisting them)."""
        from protocol.messages import constraint_id

        return [Relative(constraint_id("match", t, s), "match", t, s, z, info)
                for t, s, z, info, _score in result.matches]
