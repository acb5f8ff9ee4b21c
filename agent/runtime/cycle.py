"""The mapbuilder cycle (1 Hz by default): optimise, then match in the time left, then maybe
rebuild the global map.

:meth:`MapbuilderCycle.step` optimises the agent's :class:`FleetGraph` when it changed and (on
the master) chooses lockdowns; :meth:`MapbuilderCycle.match` runs the matcher's own
candidate -> prior -> match -> validation cycle (``agent.mapbuilder.matcher.cycle``) on a
snapshot of the graph, so the agent can run it in a worker thread while its event loop keeps
sending and receiving. Both are plain computation: the agent persists and publishes what they
return. Keeping I/O out makes the cycle testable on its own and keeps its timings honest.

Who matches what (the paper's split): a robot matches its current and recent submaps against
overlapping ones (the robot-side policy), the GCS any overlapping pair not yet joined (the GCS
policy). A loop closure is always filed with the older submap as its target (its id is
deterministic, ``protocol.messages.constraint_id``), so two agents finding the same pair name
it alike and every graph holds it once.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import inverse
from agent.runtime.fleet_graph import FleetGraph
from gcs_master.lockdown import LockdownPolicy
from protocol.submap import SubmapId

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CycleOptions:
    """How a cycle spends its time.

    - ``match_budget_s``: wall seconds one matching pass may take (one search may overrun it).
    - ``matcher``: search for loop closures at all.
    - ``matcher_duty``: largest fraction of wall time the matcher may use (the agent enforces
      it): searches are expensive on a CPU rasteriser, and the front-end and transport must
      keep up with the clock.
    - ``robot_policy``: True on robots (recent own submaps), False on the GCS (any pair).
    - ``local_above``: on a graph of more nodes than this, a cycle re-solves only the
      neighbourhood (``local_depth`` edges) of what changed since the last solve, with the rest
      held (``SpaOptimizer.optimize_local``), and a full solve every ``full_every`` cycles
      that optimise (docs/agent.md, "Scale"); smaller graphs are solved whole every time.
    """

    match_budget_s: float = 0.5
    matcher: bool = True
    matcher_duty: float = 0.2
    robot_policy: bool = True
    local_above: int = 1000
    local_depth: int = 4
    full_every: int = 30


@dataclass(slots=True)
class CycleResult:
    """What one step did and how long each part took (wall seconds)."""

    optimize_s: float = 0.0
    match_s: float = 0.0
    build_s: float = 0.0
    iterations: int = 0
    optimized: bool = False
    local: bool = False
    """The optimisation re-solved a neighbourhood only (see ``CycleOptions.local_above``)."""
    matches_tried: int = 0
    matches: list[tuple[SubmapId, SubmapId, np.ndarray, np.ndarray, float]] = field(
        default_factory=list)
    """New loop closures ``(target, source, z, information, score)``, older submap first."""
    lockdowns: list[tuple[SubmapId, np.ndarray, int]] = field(default_factory=list)


def reverse_constraint(z: np.ndarray, information: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The same measurement seen from the other end: ``inverse(z)`` with its information
    carried through the Jacobian of the inverse (``info' = J^-T info J^-1``)."""
    x, y, t = (float(v) for v in z)
    c, s = np.cos(t), np.sin(t)
    jac = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])
    jinv = np.linalg.inv(jac)
    info = jinv.T @ information @ jinv
    return inverse(np.asarray(z, dtype=np.float64)), 0.5 * (info + info.T)


def older_first(target: SubmapId, source: SubmapId, z: np.ndarray, info: np.ndarray
                ) -> tuple[SubmapId, SubmapId, np.ndarray, np.ndarray]:
    if (target.robot, target.seq) <= (source.robot, source.seq):
        return target, source, z, info
    zr, ir = reverse_constraint(z, info)
    return source, target, zr, ir


class MapbuilderCycle:
    """Optimise the fleet graph, choose lockdowns (master), and run the matcher's cycle."""

    def __init__(self, graph: FleetGraph, me: str, options: CycleOptions | None = None,
                 lockdown_policy: LockdownPolicy | None = None) -> None:
        from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions

        self.graph = graph
        self.me = me
        self.options = options or CycleOptions()
        self.policy = lockdown_policy
        self.optimizer = SpaOptimizer(SpaOptions())
        self._optimized_version = -1
        self._since_full: int | None = None  # None: no full solve yet (the first one is)
        self._matching = None

    def _matching_cycle(self):
        if self._matching is None:
            from agent.mapbuilder.matcher.cycle import MatchingCycle
            from agent.mapbuilder.matcher.joins import JoinGate

            # first joins between pieces of the map need two agreeing matches that fit the
            # GPS-anchored estimate (look-alike rooms; see agent/mapbuilder/matcher/joins.py)
            self._matching = MatchingCycle(budget_s=self.options.match_budget_s,
                                           joins=JoinGate())
        return self._matching

    def open_matcher_gpu(self) -> None:
        """Open the GPU device and correlation pipeline the matcher will use (seconds on
        lavapipe, once per process), so that its first pass does not pay for them; nothing
        when the agent does not match or its matcher does not use the GPU."""
        if self.options.matcher and self._matching_cycle().matcher.options.use_gpu:
            from agent.mapbuilder.matcher.exhaustive import gpu_correlator

            gpu_correlator()

    def snapshot(self):
        """A copy of the graph and the submap table for :meth:`match` to read in a thread.

        The copy holds no lockdown fixed: a lockdown is the fleet's agreement on coordinates
        (what every optimiser holds still), not a measurement. Fixed, two locked submaps would
        have a relative covariance of zero, so the matcher's prior (floored at a few cm) and
        the validation's held boundary would pin every loop closure to the current estimate,
        even where that estimate is metres off (docs/agent.md, "Lockdowns and loop closures").
        Unfixed, at the same poses, their uncertainty is what the constraints say."""
        g = self.graph.graph.copy()
        for key in self.graph.lockdowns:
            if key in g:
                g.unfix(key)
        return g, dict(self.graph.submaps)

    def match(self, snapshot, now: float) -> tuple[int, list]:
        """One matching pass on ``snapshot``: ``(searches tried, accepted loop closures)``.

        Thread-safe with respect to the live graph (it reads only the snapshot); only one pass
        may run at a time (the matcher remembers which pairs it tried).
        """
        graph, submaps = snapshot
        robot = self.me if self.options.robot_policy else None
        report = self._matching_cycle().run(graph, submaps, robot=robot, now=now)
        found = []
        for mc in report.accepted:
            t, s, z, info = older_first(mc.target, mc.source, np.asarray(mc.z, dtype=float),
                                        np.asarray(mc.information, dtype=float))
            found.append((t, s, z, info, float(mc.score)))
        return len(report.tried), found

    def _optimize(self):
        """A full solve, or (on a large graph, between full ones) a local one around what
        changed; returns the optimiser's result and whether it was local."""
        g, opt = self.graph.graph, self.options
        touched = self.graph.take_touched()
        if (len(g) <= opt.local_above or touched is None or not touched
                or self._since_full is None or self._since_full + 1 >= opt.full_every):
            self._since_full = 0
            return self.optimizer.optimize(g), False
        self._since_full += 1
        keys = [k for k in touched if k in g]
        return self.optimizer.optimize_local(g, keys, depth=opt.local_depth), True

    def step(self, now: float, match: bool = True) -> CycleResult:
        """Optimise if the graph changed, choose lockdowns (master), then (``match``) run one
        matching pass inline. The agent passes ``match=False`` and runs :meth:`match` in a
        worker thread instead, so that a long search never stalls its event loop."""
        result = CycleResult()
        start = time.perf_counter()
        if self.graph.version != self._optimized_version and len(self.graph.graph) > 0:
            res, result.local = self._optimize()
            result.optimize_s = time.perf_counter() - start
            result.iterations = int(res.iterations)
            result.optimized = True
            self._optimized_version = self.graph.version
        if self.policy is not None:
            g = self.graph.graph  # the graph's own order and array: no per-pose dict
            result.lockdowns = self.policy.select_array(g.keys(), g.pose_array())
        if self.options.matcher and match:
            t0 = time.perf_counter()
            tried, found = self.match(self.snapshot(), now)
            result.match_s = time.perf_counter() - t0
            result.matches_tried = tried
            result.matches = found
        return result
