"""One matching cycle: candidates -> prior -> match -> validation, within a time budget.

Pure computation: it takes the pose graph and the submaps, and returns the accepted ``match``
constraints for the runtime to publish and add to the graph. It never touches the network.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.candidates import (
    CandidateSelector,
    Footprint,
    Pair,
    local_known_box,
)
from agent.mapbuilder.matcher.joins import Candidate, JoinGate
from agent.mapbuilder.matcher.matcher import MatchResult, SubmapMatcher
from agent.mapbuilder.matcher.prior import (
    GraphIndex,
    PriorOptions,
    index_graph,
    relative_pose_prior,
)
from agent.mapbuilder.matcher.validation import MatchValidator, RejectionCounts, ValidationResult
from protocol.submap import Submap, SubmapId


@dataclass(frozen=True)
class MatchConstraint:
    """An accepted match: ``z = relative(x_target, x_source)`` with its information (frame of
    the target), ready to be published as a ``match`` constraint."""

    target: SubmapId
    source: SubmapId
    z: NDArray[np.float64]
    information: NDArray[np.float64]
    score: float
    kind: str = "match"


@dataclass
class CycleReport:
    accepted: list[MatchConstraint] = field(default_factory=list)
    tried: list[tuple[Pair, MatchResult, ValidationResult | None]] = field(default_factory=list)
    seconds: float = 0.0


def joined_pairs(graph) -> set[frozenset]:
    """Pairs already joined directly by a constraint (odometry, match, operator), read from
    the graph's edge arrays (no per-edge objects: thousands of constraints every cycle)."""
    a, keys = graph.arrays(), graph.keys()
    return {frozenset((keys[i], keys[j])) for i, j in zip(a["ei"].tolist(), a["ej"].tolist(),
                                                          strict=True)}


class MatchingCycle:
    def __init__(self, matcher: SubmapMatcher | None = None,
                 validator: MatchValidator | None = None,
                 selector: CandidateSelector | None = None,
                 prior_options: PriorOptions | None = None, budget_s: float = 0.5,
                 joins: JoinGate | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        """``joins``: when given, a match that would join two pieces of the graph not yet
        joined by relative constraints needs the extra evidence of :mod:`.joins` (the agent
        runtime passes one; None keeps plain validation). ``clock``: what ``budget_s`` is
        counted in (wall seconds; a benchmark on a shared machine may pass CPU time)."""
        self.matcher = matcher or SubmapMatcher()
        self.joins = joins
        self.validator = validator or MatchValidator()
        self.selector = selector or CandidateSelector()
        self.prior_options = prior_options or PriorOptions()
        self.budget_s = budget_s
        self.clock = clock
        self._index: GraphIndex | None = None
        self.rejections = RejectionCounts()
        # local known-cell box per submap, with the revision it was computed for
        self._boxes: dict[SubmapId, tuple[int, tuple[float, float, float, float]]] = {}

    def footprint_arrays(self, graph, submaps: Mapping[SubmapId, Submap]
                         ) -> tuple[list[SubmapId], NDArray[np.float64]]:
        """The placed submaps and the world boxes ``(n, 4)`` of their known cells at their
        current poses: the local boxes cached per revision, moved by the poses in one
        vectorised pass (the same arithmetic as :func:`footprint`, per submap)."""
        index = graph._index
        sids, rows, boxes = [], [], []
        for sid, sm in submaps.items():
            row = index.get(sid)
            if row is None:
                continue
            cached = self._boxes.get(sid)
            if cached is None or cached[0] != sm.revision:
                cached = (sm.revision, local_known_box(sm))
                self._boxes[sid] = cached
            sids.append(sid)
            rows.append(row)
            boxes.append(cached[1])
        if not sids:
            return [], np.zeros((0, 4))
        poses = graph.arrays()["poses"][np.array(rows, dtype=np.int64)]
        b = np.array(boxes, dtype=np.float64)
        cx = b[:, [0, 2, 0, 2]]  # corners as footprint() orders them
        cy = b[:, [1, 1, 3, 3]]
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        wx = poses[:, 0:1] + c * cx - s * cy
        wy = poses[:, 1:2] + s * cx + c * cy
        return sids, np.stack([wx.min(1), wy.min(1), wx.max(1), wy.max(1)], axis=1)

    def footprints(self, graph, submaps: Mapping[SubmapId, Submap]) -> dict[SubmapId, Footprint]:
        """:meth:`footprint_arrays` as :class:`Footprint` objects by submap."""
        sids, world = self.footprint_arrays(graph, submaps)
        return {sid: Footprint(tuple(w)) for sid, w in zip(sids, world.tolist(), strict=True)}

    def try_pair(self, graph, submaps: Mapping[SubmapId, Submap], pair: Pair,
                 index: GraphIndex | None = None
                 ) -> tuple[MatchResult, ValidationResult | None]:
        target, source = pair
        prior = relative_pose_prior(graph, target, source, self.prior_options, index)
        result = self.matcher.match(submaps[source], submaps[target], prior)
        if not result.proposed:
            self.rejections.add(result.reason)
            return result, None
        check = self.validator.validate(graph, target, source, result.pose, result.information)
        self.rejections.add(check.reason)
        return result, check

    def _left_out(self, pair: Pair, covered: Mapping[SubmapId, list[SubmapId]]) -> bool:
        """Robot policy, with the closures found so far (this pass's too): my submap has its
        ``robot_closures``, or a closure already ties one end to a neighbour of the other."""
        other, mine = pair
        if len(covered.get(mine, ())) >= self.selector.options.robot_closures:
            return True
        return (self.selector.is_covered(other, covered.get(mine, ()))
                or self.selector.is_covered(mine, covered.get(other, ())))

    def run(self, graph, submaps: Mapping[SubmapId, Submap], robot: str | None = None,
            now: float = 0.0) -> CycleReport:
        """Try candidates until the budget is spent; ``robot`` selects the robot-side policy,
        ``None`` the GCS policy. Accepted constraints are returned, not added to ``graph``."""
        start, budget_start = time.perf_counter(), self.clock()
        # robot policy: the loop closures so far, by each end
        covered: dict[SubmapId, list[SubmapId]] = {}
        if robot is not None:
            joined = joined_pairs(graph)
            closures = self.selector.closures(robot, joined)
            pairs = self.selector.robot_candidates(robot, self.footprints(graph, submaps),
                                                   joined, closures)
            covered = {m: list(closures.get(m, ())) for m in {p[1] for p in pairs}}
        else:  # thousands of footprints: arrays, and the pairs kept between passes
            sids, boxes = self.footprint_arrays(graph, submaps)
            a = graph.arrays()
            ids = self.selector.ids_of(graph.keys())
            pairs = self.selector.gcs_pairs(sids, boxes, now, (ids[a["ei"]], ids[a["ej"]]))
        report = CycleReport()
        index = None
        for pair in pairs:
            if self.clock() - budget_start > self.budget_s:
                break
            if robot is not None and self._left_out(pair, covered):
                continue
            if index is None:  # the last pass's index, grown by what is new
                index = self._index = index_graph(graph, self._index)
            self.selector.mark_tried(pair, now)
            result, check = self.try_pair(graph, submaps, pair, index)
            report.tried.append((pair, result, check))
            if check is not None and check.accepted:
                cand = Candidate(pair[0], pair[1], result.pose, result.information,
                                 result.score)
                for c in (self.joins.offer(graph, cand) if self.joins is not None else [cand]):
                    report.accepted.append(MatchConstraint(c.target, c.source, c.z,
                                                           c.information, c.score))
                    if robot is not None:
                        covered.setdefault(c.target, []).append(c.source)
                        covered.setdefault(c.source, []).append(c.target)
        report.seconds = time.perf_counter() - start
        return report
