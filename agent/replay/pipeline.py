"""The offline mapping pipeline: front-end per robot, pose graph, loop closure, optimisation.

Readings of one or more robots are merged in stamp order (each robot's odometry first
re-stamped by the offset its turns show against the laser's, where the profile's
``odometry_offset`` is on). Each robot's ``LocalSlam`` makes
submaps and odometry constraints; every closed submap becomes a source for matching against the
closed submaps of its own connected component whose optimised footprints overlap (the prior
comes from the graph: path search or optimiser covariance), and accepted, validated matches join
the graph, which is re-optimised. Robots start in unknown frames: until a robot's component is
joined to another, its newly closed submaps are also matched against the other components with
a wide window over all headings, and two agreeing matches join the components (one look-alike
cannot merge two maps). Each scan's pose is its submap's optimised pose composed with its pose in
the submap, as the front-end reported it.

Pure computation: no files, no clock but ``time.perf_counter`` for the report.
"""

from __future__ import annotations

import dataclasses
import heapq
import time
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, relative, wrap_angle
from agent.mapbuilder.matcher import (
    MatchValidator,
    PosePrior,
    RejectionCounts,
    SearchWindow,
    SubmapMatcher,
    relative_pose_prior,
)
from agent.mapbuilder.matcher.candidates import (
    Footprint,
    footprint,
    local_known_box,
    near_any,
)
from agent.mapbuilder.matcher.joins import (
    Candidate,
    JoinGate,
    JoinOptions,
    alignment,
    disagreement,
    strongest_per_piece,
)
from agent.mapbuilder.matcher.prior import index_graph
from agent.mapbuilder.matcher.window import uncertainty_window
from agent.mapbuilder.optimizer import (
    GraphError,
    PoseGraph,
    SpaOptimizer,
    SpaOptions,
    relative_covariance,
)
from agent.replay.consistency import Overlay, overlay
from agent.replay.profile import ReplayProfile, load_profile
from agent.sensors import LaserScan, SensorReading
from agent.slam import LocalSlam, OdometryConstraint, SubmapClosed, SubmapUpdated
from agent.slam.odometry_offset import OdometryRestamper
from protocol.submap import Submap, SubmapId

_UNJOINED_SPACING = 10_000.0
"""Robots not yet joined to the first one are parked this far apart (m) in the graph's frame,
so their footprints never overlap by accident before the matcher has joined them."""


_DESCRIPTOR_BINS = 24
_DESCRIPTOR_RANGE_M = 24.0


@dataclass
class RobotStream:
    """One robot's readings in stamp order; ``stamp_offset`` is added to its stamps to get the
    original log's stamps (for the trajectory and the relations)."""

    robot: str
    readings: Iterable[SensorReading]
    stamp_offset: float = 0.0


@dataclass
class ReplayResult:
    stamps: NDArray[np.float64]
    """(N,) log stamps of every scan, in the order they were processed."""
    poses: NDArray[np.float64]
    """(N, 3) optimised scan poses in the map frame."""
    robots: list[str]
    """Robot of each scan."""
    graph: PoseGraph
    submaps: dict[SubmapId, Submap]
    loop_closures: int
    """Accepted match constraints (within and across robots)."""
    inter_robot: int
    """Of those, between different robots."""
    components: list[list[str]]
    """Groups of robots joined into one map (one group = everyone joined)."""
    rejections: dict[str, int]
    match_tries: int
    seconds: dict[str, float] = field(default_factory=dict)
    """CPU-side time by stage: frontend, matching, optimizing, total."""
    scan_submaps: list[SubmapId] = field(default_factory=list)
    """The submap each scan belongs to (its pose is that submap's pose (+) its local pose)."""
    local_poses: NDArray[np.float64] | None = None
    """(N, 3) each scan's pose in its submap's frame, as the front-end reported it."""
    odometry_offsets: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    """Per robot, each change of its odometry's estimated offset: (scan stamp, seconds)."""

    @property
    def scans(self) -> int:
        return len(self.stamps)


class ReplayPipeline:
    """Replays robot streams through the full mapping pipeline (see the module docstring)."""

    def __init__(self, profile: ReplayProfile | str = "carmen") -> None:
        self.profile = load_profile(profile) if isinstance(profile, str) else profile
        p = self.profile
        self.matcher = SubmapMatcher(p.matcher)
        self.global_matcher = SubmapMatcher(dataclasses.replace(
            p.matcher, window=p.global_search.window, min_score=p.global_search.min_score))
        self.validator = MatchValidator(p.validation)
        self.optimizer = SpaOptimizer(SpaOptions())
        self.graph = PoseGraph()
        self.rejections = RejectionCounts()
        self.submaps: dict[SubmapId, Submap] = {}
        self.closed: list[SubmapId] = []
        self._boxes: dict[SubmapId, tuple[float, float, float, float]] = {}
        self._component: dict[str, int] = {}
        g = p.global_search
        # joins of robots in unknown frames: two agreeing matches (the runtime's rule; the
        # pieces' fixed first nodes are arbitrary gauges, not fleet-frame anchors)
        self.joins = JoinGate(JoinOptions(agree_m=g.agree_m, agree_deg=g.agree_deg,
                                          max_pending=g.max_pending, fixed_nodes_anchor=False,
                                          min_evidence=g.min_join_evidence))
        self._loop_pending: list[Candidate] = []
        self._descriptors: dict[SubmapId, NDArray[np.float64]] = {}
        self._tried: set[tuple[SubmapId, SubmapId]] = set()
        self.loop_closures = 0
        self.inter_robot = 0
        self.match_tries = 0
        self._t = {"frontend": 0.0, "matching": 0.0, "optimizing": 0.0}

    # ------------------------------------------------------------------ driving
    def run(self, streams: list[RobotStream],
            progress: Callable[[int], None] | None = None) -> ReplayResult:
        """Replay every stream (merged in log-stamp order) and return the optimised result."""
        if not streams:
            raise ValueError("replay: no robot streams given")
        names = [s.robot for s in streams]
        if len(set(names)) != len(names):
            raise ValueError(f"replay: robot names must be unique, got {names}")
        start = time.perf_counter()
        self.start(names)
        slams = {s.robot: LocalSlam(s.robot, self.profile.slam) for s in streams}
        offsets = {s.robot: s.stamp_offset for s in streams}
        restampers: dict[str, OdometryRestamper] = {
            s.robot: rs for s in streams if (rs := self.profile.restamper()) is not None}
        streams = [dataclasses.replace(s, readings=restampers[s.robot].restamp(s.readings))
                   if s.robot in restampers else s for s in streams]
        merged = heapq.merge(*(_tagged(s, k) for k, s in enumerate(streams)),
                             key=lambda t: t[0])
        scan_robot: list[str] = []
        scan_stamp: list[float] = []
        scan_sid: list[SubmapId] = []
        scan_local: list[NDArray[np.float64]] = []
        for _, robot, reading in merged:
            slam = slams[robot]
            t0 = time.perf_counter()
            events = slam.add(reading)
            self._t["frontend"] += time.perf_counter() - t0
            self.consume(events)
            if isinstance(reading, LaserScan):
                sid, local = slam.current_pose()
                scan_robot.append(robot)
                scan_stamp.append(reading.stamp + offsets[robot])
                scan_sid.append(sid)
                scan_local.append(local)
                if progress is not None:
                    progress(len(scan_stamp))
        for slam in slams.values():
            self.consume(slam.finish())
        self.finish()
        nodes = self.graph.poses()
        base = np.array([nodes[s] for s in scan_sid]).reshape(-1, 3)
        poses = compose(base, np.array(scan_local).reshape(-1, 3))
        self._t["total"] = time.perf_counter() - start
        return ReplayResult(
            stamps=np.array(scan_stamp), poses=poses, robots=scan_robot, graph=self.graph,
            submaps=self.submaps, loop_closures=self.loop_closures,
            inter_robot=self.inter_robot, components=self.components(),
            rejections=self.rejections.as_dict(), match_tries=self.match_tries,
            seconds=dict(self._t), scan_submaps=scan_sid,
            local_poses=np.array(scan_local).reshape(-1, 3),
            odometry_offsets={r: list(x.changes) for r, x in restampers.items()})

    def start(self, robots: list[str]) -> None:
        """Give each robot its first submap's node, fixed as its component's gauge; robots
        after the first are parked far apart (unknown frames) until the matcher joins them."""
        for name in robots:
            if name in self._component:
                raise ValueError(f"replay: robot {name!r} was already started")
            k = len(self._component)
            self._component[name] = k
            first = SubmapId(name, 0)
            self.graph.add_node(first, np.array([_UNJOINED_SPACING * k, 0.0, 0.0]))
            self.graph.set_fixed(first)

    def finish(self) -> None:
        """The final full optimisation."""
        t0 = time.perf_counter()
        self.optimizer.optimize(self.graph)
        self._t["optimizing"] += time.perf_counter() - t0

    def consume(self, events: list) -> None:
        """Take one batch of front-end events (as ``LocalSlam.add`` returns them): grid
        revisions, closes (each closed submap is matched at once) and odometry constraints."""
        closed = []
        for ev in events:
            if isinstance(ev, SubmapUpdated):
                self.submaps[ev.submap.id] = ev.submap
            elif isinstance(ev, SubmapClosed):
                self.submaps[ev.submap.id] = ev.submap
                self._boxes[ev.submap.id] = local_known_box(ev.submap)
                closed.append(ev.submap.id)
            elif isinstance(ev, OdometryConstraint):
                self.graph.add_node(ev.to, compose(self.graph.pose(ev.frm), ev.z))
                self.graph.add_edge(ev.frm, ev.to, ev.z, ev.information, kind="odometry")
        for sid in closed:
            self._close_loops(sid)
            self.closed.append(sid)

    # ------------------------------------------------------------------ components
    def components(self) -> list[list[str]]:
        """Groups of robots joined into one map, in start order (one group: all joined)."""
        groups: dict[int, list[str]] = {}
        for r in self._component:
            groups.setdefault(self._find(r), []).append(r)
        return list(groups.values())

    def _find(self, robot: str) -> int:
        return self._component[robot]

    def _same_component(self, a: SubmapId, b: SubmapId) -> bool:
        return self._find(a.robot) == self._find(b.robot)

    def _join(self, moving: int, onto: int, align: NDArray[np.float64]) -> None:
        """Move every node of component ``moving`` by ``align`` and merge it into ``onto``."""
        for key, pose in self.graph.poses().items():
            if self._component[key.robot] == moving:
                if self.graph.is_fixed(key):
                    self.graph.unfix(key)
                self.graph.set_pose(key, compose(align, pose))
        for r, c in self._component.items():
            if c == moving:
                self._component[r] = onto

    # ------------------------------------------------------------------ loop closure
    def _footprint(self, sid: SubmapId) -> Footprint:
        return footprint(self._boxes[sid], self.graph.pose(sid))

    def _eligible(self, target: SubmapId, source: SubmapId) -> bool:
        ex = self.profile.candidates.exclude_neighbours
        return not (target.robot == source.robot and abs(target.seq - source.seq) <= ex)

    def _close_loops(self, source: SubmapId) -> None:
        if source not in self.graph:
            return
        t0 = time.perf_counter()
        accepted = self._local_matches(source)
        others = [s for s in self.closed if not self._same_component(s, source)]
        if others:
            accepted += self._global_matches(source, others)
        self._t["matching"] += time.perf_counter() - t0
        if accepted:
            t0 = time.perf_counter()
            self.optimizer.optimize(self.graph)
            self._t["optimizing"] += time.perf_counter() - t0

    def _local_matches(self, source: SubmapId) -> int:
        """Match ``source`` against overlapping closed submaps of its own component."""
        p = self.profile
        fp = self._footprint(source)
        scored = []
        for target in self.closed:
            if not self._same_component(target, source) or not self._eligible(target, source):
                continue
            ov = fp.overlap(self._footprint(target))
            if ov >= p.candidates.min_overlap:
                near = target.robot == source.robot and abs(target.seq - source.seq) <= p.near_seq
                scored.append((near, -ov, target))
        # loop closures first: the submaps just before this one overlap it most, but the
        # odometry chain already ties them; a distant revisit is what corrects drift
        scored.sort(key=lambda t: (t[0], t[1]))
        if not scored:
            return 0
        index = index_graph(self.graph) if p.loop_prior == "graph" else None
        accepted = 0
        covered: list[SubmapId] = []
        tries = 0
        for near, _, target in scored:
            if tries >= p.max_local_tries:
                break
            if near_any(target, covered, p.covered_neighbours):
                continue  # a constraint to a neighbour of this target already exists
            tries += 1
            estimate = relative(self.graph.pose(target), self.graph.pose(source))
            if index is None:  # flat: the window centred on the estimate (see the profile)
                prior = PosePrior(estimate, source="poses")
            else:
                prior = relative_pose_prior(self.graph, target, source, index=index)
            window = None if near else self._loop_window(target, source)
            res = self._try(self.matcher, target, source, prior, validate=False, window=window)
            if res is None:
                continue
            if p.local_max_conflict is not None and overlay(
                    self.submaps[source], self.submaps[target], res.pose
            ).conflict > p.local_max_conflict:
                self.rejections.add("free_space_conflict")
                continue
            mate = None
            if self._large_correction(estimate, res.pose):
                hyp = Candidate(target, source, res.pose, res.information, res.score)
                mate = self._agreeing(hyp, self._loop_pending)
                if mate is None:
                    self._loop_pending = [*self._loop_pending[-31:], hyp]
                    self.rejections.add("unconfirmed")
                    continue
                if p.check_large_corrections and not self._consistent_join(
                        source, target, res.pose, p.global_search.conflict_sources):
                    # two neighbouring sources see the same corridor: their agreement alone
                    # does not tell a look-alike from real drift (ACES: 3.4 m along one)
                    self.rejections.add("free_space_conflict")
                    continue
            if not self._validated(target, source, res.pose, res.information):
                continue
            edge = self._add_match(target, source, res.pose, res.information)
            if mate is not None:
                self._loop_pending.remove(mate)
                if not self._validated(mate.target, mate.source, mate.z, mate.information):
                    # the graph with this match rejects its mate: nothing confirms the
                    # correction any more, so it goes too
                    self._remove_match(edge, target, source)
                    continue
                self._add_match(mate.target, mate.source, mate.z, mate.information)
                accepted += 1
            accepted += 1
            covered.append(target)
        return accepted

    def _large_correction(self, estimate: NDArray, z: NDArray) -> bool:
        p = self.profile
        c = relative(estimate, z)
        return bool(np.hypot(c[0], c[1]) > p.confirm_beyond_m
                    or abs(wrap_angle(c[2])) > np.radians(p.confirm_beyond_deg))

    def _validated(self, target: SubmapId, source: SubmapId, z: NDArray, info: NDArray
                   ) -> bool:
        check = self.validator.validate(self.graph, target, source, z, info)
        self.rejections.add(check.reason)
        return check.accepted

    def _loop_window(self, target: SubmapId, source: SubmapId) -> SearchWindow | None:
        """The matcher's window widened to the graph's uncertainty of ``target -> source``
        (``ReplayProfile.loop_window``; ``None``: the matcher's own window)."""
        opts = self.profile.loop_window
        if opts is None:
            return None
        try:
            cov = relative_covariance(self.graph, target, source)
        except GraphError:
            return None
        return uncertainty_window(self.matcher.options.window, cov, opts)

    def _try(self, matcher: SubmapMatcher, target: SubmapId, source: SubmapId,
             prior: PosePrior, validate: bool = True, window: SearchWindow | None = None):
        self.match_tries += 1
        self._tried.add((target, source))
        res = matcher.match(self.submaps[source], self.submaps[target], prior, window)
        if not res.proposed:
            self.rejections.add(res.reason)
            return None
        if not validate:
            return res
        if not self._validated(target, source, res.pose, res.information):
            return None
        self._add_match(target, source, res.pose, res.information)
        return res

    def _add_match(self, target: SubmapId, source: SubmapId, z: NDArray, information: NDArray
                   ) -> Hashable:
        """Add the match constraint ``target -> source``; returns its edge id."""
        edge = self.graph.add_edge(target, source, z, information, kind="match",
                                   robust=self.profile.match_robust)
        self.loop_closures += 1
        if target.robot != source.robot:
            self.inter_robot += 1
        return edge

    def _remove_match(self, edge: Hashable, target: SubmapId, source: SubmapId) -> None:
        """Undo ``_add_match`` (its edge id ``edge``)."""
        self.graph.remove_edge(edge)
        self.loop_closures -= 1
        if target.robot != source.robot:
            self.inter_robot -= 1

    def _global_matches(self, source: SubmapId, others: list[SubmapId]) -> int:
        """Wide search of ``source`` (its component not yet joined to ``others``'): the targets
        whose rotation-invariant shape descriptor is closest, not yet tried with it; the best
        proposal to each other piece goes to the join gate, the strongest first."""
        g = self.profile.global_search
        mine = self._descriptor(source)
        ranked = sorted((float(np.abs(self._descriptor(t) - mine).sum()), t) for t in others
                        if (t, source) not in self._tried)
        picks = [t for _, t in ranked[:g.tries_per_submap]]
        flat = PosePrior(np.zeros(3), source="global")
        proposals = []
        for target in picks:
            res = self._try(self.global_matcher, target, source, flat, validate=False)
            if res is not None:
                proposals.append(Candidate(target, source, res.pose, res.information, res.score))
        # the source speaks by its best proposal to each other piece (``strongest_per_piece``)
        for cand in strongest_per_piece(proposals, lambda sid: self._find(sid.robot)):
            target = cand.target
            vetoed = self.joins.counts.vetoed
            pair = self.joins.offer(self.graph, cand, confirm=self._confirm_join)
            if not pair:
                if self.joins.counts.vetoed > vetoed:
                    self.rejections.add("free_space_conflict")
                continue
            moving, onto = self._find(source.robot), self._find(target.robot)
            self._join(moving, onto, alignment(self.graph, target, source, cand.z))
            for c in pair:
                self._add_match(c.target, c.source, c.z, c.information)
            return 2
        return 0

    def _confirm_join(self, mate: Candidate, cand: Candidate) -> bool:
        """The join gate's last check on two agreeing matches: ``cand``'s alignment must not
        put the source robot's walls on the other component's free space, judged over the
        full ``join_sources`` of its closed submaps (a robot that has mapped fewer waits: its
        first submaps see one place, and a look-alike of that place fits them all)."""
        g = self.profile.global_search
        if sum(1 for s in self.closed if s.robot == cand.source.robot) < g.join_sources:
            return False
        return self._consistent_join(cand.source, cand.target, cand.z, g.join_sources)

    def _consistent_join(self, source: SubmapId, target: SubmapId, z: NDArray,
                         sources: int) -> bool:
        """Whether, moved where the match ``z`` puts ``source``, the source robot's last
        ``sources`` submaps put few of their walls on free space of the target's component
        (see ``GlobalSearchOptions``). Within one component (a large loop correction) the
        source robot's own recent chain (``near_seq``) is left out of the target side: it
        moves with the source."""
        g = self.profile.global_search
        align = alignment(self.graph, target, source, z)
        mine = [s for s in self.closed if s.robot == source.robot][-sources:]
        if source not in mine:
            mine.append(source)
        near = self.profile.near_seq
        theirs = [(t, self._footprint(t)) for t in self.closed if self._same_component(t, target)
                  and not (t.robot == source.robot and abs(t.seq - source.seq) <= near)]
        total = Overlay(0, 0)
        for s in mine:
            moved = compose(align, self.graph.pose(s))
            fp = footprint(self._boxes[s], moved)
            ranked = sorted(((fp.overlap(tfp), t) for t, tfp in theirs), key=lambda o: -o[0])
            for ov, t in ranked[:g.conflict_targets]:
                if ov <= 0:
                    break
                z = relative(self.graph.pose(t), moved)
                total = total + overlay(self.submaps[s], self.submaps[t], z)
        return total.observed >= g.min_observed and total.conflict <= g.max_conflict

    def _descriptor(self, sid: SubmapId) -> NDArray[np.float64]:
        """Normalised histogram of the occupied cells' distances from their centroid: the
        same for any rotation and translation of the submap, so it ranks candidates for a
        search in unknown frames at no cost."""
        d = self._descriptors.get(sid)
        if d is None:
            pts = self.submaps[sid].occupied_points()
            if len(pts) == 0:
                d = np.zeros(_DESCRIPTOR_BINS)
            else:
                r = np.hypot(*(pts[:, :2] - pts[:, :2].mean(axis=0)).T)
                h, _ = np.histogram(r, bins=_DESCRIPTOR_BINS, range=(0.0, _DESCRIPTOR_RANGE_M))
                d = h / max(h.sum(), 1)
            self._descriptors[sid] = d
        return d

    def _agreeing(self, hyp: Candidate, pending: list[Candidate]) -> Candidate | None:
        """A held loop closure from another source submap of ``hyp``'s component whose
        correction agrees with ``hyp``'s (``joins.disagreement``: both from the current graph,
        compared at the two source submaps, the rule the join gate applies to joins)."""
        g = self.profile.global_search
        limit_rad = np.radians(g.agree_deg)
        for h in pending:
            if h.source == hyp.source or not (self._same_component(h.source, hyp.source)
                                              and self._same_component(h.target, hyp.source)):
                continue
            m, rad = disagreement(self.graph, hyp, h)
            if m <= g.agree_m and rad <= limit_rad:
                return h
        return None


def _tagged(stream: RobotStream, k: int):
    """``((log stamp, stream index), robot, reading)`` for a stamp-ordered merge."""
    for r in stream.readings:
        yield (r.stamp + stream.stamp_offset, k), stream.robot, r
