"""The fleet's pose graph as one agent knows it, built from messages that arrive in any order.

Constraints, priors, lockdowns and submap grids travel on different keys and priority classes, so
an edge can arrive before either of its submaps and a lockdown before the submap it fixes. This
class holds such items until they can be placed, gives every new node a first pose guess (from a
lockdown, a GPS prior, or an odometry chain to a node already placed) and keeps the optimiser's
graph in step. Pure bookkeeping: no I/O, no clocks.

GPS priors carry a correlated error: consumer GPS wanders slowly (the paper: "slow drifts ...
as transient GPS noise is filtered into ground-truth data"; the simulator: a Gauss-Markov error
with a 30 s correlation time), and the front-end emits one prior per submap, every few seconds,
each with the per-fix sigma. Taken as independent, N priors over T seconds would claim sqrt(N)
times the accuracy they have: about T / (2 tau) of them are independent. Each GPS prior's
information is therefore scaled by ``min(1, dt / (2 tau))``, ``dt`` the clock time since the
same robot's previous GPS prior (by stamp; the first counts fully). The mean the priors pull the
map to is unchanged; what changes is the uncertainty the graph reports (the matcher's priors and
the join gate's test read it), which is then honest for a robot with two priors and for one
with fifty. Weights depend only on the priors held, so agents holding the same items agree.

Gauge: a component of the graph with no prior and no fixed node has no unique solution. Every node
therefore carries a vanishingly weak prior (``GAUGE_INFORMATION``, a standard deviation of 10 km)
at its first guess: it makes every system well posed and moves no estimate by more than
micrometres, so agents whose first guesses differ still agree.
"""

from __future__ import annotations

import bisect
import contextlib
from collections.abc import Hashable
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import compose, inverse
from agent.mapbuilder.optimizer import GraphError, PoseGraph
from agent.runtime.packed_submaps import pack
from protocol.submap import Submap, SubmapId

GAUGE_INFORMATION = np.diag([1e-8, 1e-8, 1e-8])
GPS_CORRELATION_S = 30.0
"""Correlation time (clock s) assumed for GPS error when weighting consecutive GPS priors."""
MIN_GPS_WEIGHT = 1e-3


@dataclass(frozen=True, slots=True)
class Relative:
    """Edge ``frm -> to`` measuring ``relative(x_frm, x_to)``, information in frm's frame."""

    id: str
    kind: str
    frm: SubmapId
    to: SubmapId
    z: np.ndarray
    information: np.ndarray


@dataclass(frozen=True, slots=True)
class Prior:
    """Unary constraint on a submap's pose in the fleet frame (GPS, operator-fixed pose)."""

    id: str
    kind: str
    node: SubmapId
    z: np.ndarray
    information: np.ndarray
    stamp: float | None = None
    """Clock time of the measurement (GPS priors are weighted by their spacing)."""


@dataclass(slots=True)
class FleetGraph:
    """Submaps, constraints and lockdowns held by one agent, mirrored into a :class:`PoseGraph`."""

    honour_lockdowns: bool = True
    """False on the master: it issues lockdowns and must not be bound by its own past ones."""
    own_robot: str | None = None
    """The robot this agent is (None on the GCS): its first submap is placed at its own origin
    when nothing else places it."""
    graph: PoseGraph = field(default_factory=PoseGraph)
    submaps: dict[SubmapId, Submap] = field(default_factory=dict)
    relatives: dict[str, Relative] = field(default_factory=dict)
    priors: dict[str, Prior] = field(default_factory=dict)
    lockdowns: dict[SubmapId, tuple[np.ndarray, int]] = field(default_factory=dict)
    _placed_edges: set[str] = field(default_factory=set)
    _pending: dict[str, Relative] = field(default_factory=dict)
    gps_correlation_s: float = GPS_CORRELATION_S
    """0 = every GPS prior at its full information (independent errors)."""
    _gps_series: dict[str, list[tuple[float, str]]] = field(default_factory=dict)
    _gps_weight: dict[str, float] = field(default_factory=dict)
    switches: dict[str, tuple[bool, int]] = field(default_factory=dict)
    """Operator switches by constraint id: (enabled, revision). A disabled constraint stays
    held (in ``relatives`` / ``priors``) but is not in the optimiser's graph."""
    pack_closed: bool = True
    """Hold closed submaps' cells compressed (``agent.runtime.packed_submaps``: lossless, decoded
    on access through a bounded cache), so memory grows with the compressed map."""
    version: int = 0
    """Bumped whenever the graph changes, so the cycle can skip an optimisation of nothing new."""
    _touched: set = field(default_factory=set)
    _touched_all: bool = False

    # --- inputs ---------------------------------------------------------------------------

    def add_submap(self, submap: Submap) -> bool:
        """A grid revision; returns True when it is newer than what was held."""
        old = self.submaps.get(submap.id)
        if old is not None and (old.revision, old.closed) >= (submap.revision, submap.closed):
            return False
        self.submaps[submap.id] = pack(submap) if self.pack_closed else submap
        if (submap.id.seq == 0 and submap.id.robot == self.own_robot
                and submap.id not in self.graph):
            # The robot's own first submap with nothing placing it yet (no GPS fix so far, as
            # indoors or in a CARMEN log): the robot maps on in its own frame. Other agents wait
            # for a GPS prior, a lockdown or a loop closure: a guess at the fleet origin would
            # put its map on top of everyone else's.
            self._add_node(submap.id, np.zeros(3))
            self._settle()
        return True

    def add_relative(self, rel: Relative) -> bool:
        if rel.id in self.relatives:
            return False
        self.relatives[rel.id] = rel
        if not self.enabled(rel.id):
            return True
        self._pending[rel.id] = rel
        self._settle()
        return True

    def add_prior(self, prior: Prior) -> bool:
        if prior.id in self.priors:
            return False
        information = np.asarray(prior.information, dtype=np.float64)
        self.priors[prior.id] = prior
        if not self.enabled(prior.id):
            return True
        if prior.node not in self.graph:
            self._add_node(prior.node, np.asarray(prior.z, dtype=np.float64))
        self._touched.add(prior.node)
        weighted = self._weighted_gps(prior)
        if not weighted:
            self.graph.add_prior(prior.node, np.asarray(prior.z, dtype=np.float64), information,
                                 kind=prior.kind, edge_id=prior.id)
        self.version += 1
        self._settle()
        return True

    def enabled(self, constraint_id: str) -> bool:
        """False while an operator switch holds the constraint off."""
        return self.switches.get(constraint_id, (True, -1))[0]

    def switch(self, constraint_id: str, enabled: bool, revision: int) -> bool:
        """Apply an operator switch (the highest revision wins); True if it was news.

        Disabling takes the constraint's edge out of the optimiser's graph (its nodes stay
        where they are; a node that only it placed keeps its pose and the gauge prior);
        enabling puts it back as if it had just arrived. Unknown ids are remembered and
        apply when the constraint arrives."""
        held = self.switches.get(constraint_id)
        if held is not None and held[1] >= revision:
            return False
        was = self.enabled(constraint_id)
        self.switches[constraint_id] = (bool(enabled), int(revision))
        if was == bool(enabled):
            return True
        if not enabled:
            with contextlib.suppress(GraphError):  # not placed yet: nothing to take out
                self.graph.remove_edge(constraint_id)
            self._placed_edges.discard(constraint_id)
            self._pending.pop(constraint_id, None)
        elif constraint_id in self.relatives:
            self._pending[constraint_id] = self.relatives[constraint_id]
            self._settle()
        elif constraint_id in self.priors:
            prior = self.priors.pop(constraint_id)
            series = self._gps_series.get(prior.node.robot, [])
            entry = (float(prior.stamp), prior.id) if prior.stamp is not None else None
            if entry in series:
                series.remove(entry)
            self.add_prior(prior)
        self.version += 1
        return True

    def gps_weight(self, prior_id: str) -> float:
        """The factor a GPS prior's information is taken at (1.0 for other priors)."""
        return self._gps_weight.get(prior_id, 1.0)

    def _weighted_gps(self, prior: Prior) -> bool:
        """Place a GPS prior at its spacing weight and re-weight the robot's next one (whose
        predecessor it now is); False when this prior is not weighted."""
        tau = self.gps_correlation_s
        if prior.kind != "gps" or prior.stamp is None or not tau > 0:
            return False
        series = self._gps_series.setdefault(prior.node.robot, [])
        entry = (float(prior.stamp), prior.id)
        i = bisect.bisect(series, entry)
        series.insert(i, entry)
        for k in (i, i + 1):
            if k >= len(series):
                continue
            dt = series[k][0] - series[k - 1][0] if k > 0 else np.inf
            w = float(np.clip(dt / (2.0 * tau), MIN_GPS_WEIGHT, 1.0))
            pid = series[k][1]
            if k != i and (self._gps_weight.get(pid) == w or not self.enabled(pid)):
                continue
            p = self.priors[pid]
            self._touched.add(p.node)
            if k != i:
                self.graph.remove_edge(pid)
            self.graph.add_prior(p.node, np.asarray(p.z, dtype=np.float64),
                                 w * np.asarray(p.information, dtype=np.float64),
                                 kind=p.kind, edge_id=pid)
            self._gps_weight[pid] = w
        return True

    def apply_lockdown(self, node: SubmapId, pose: np.ndarray, revision: int) -> bool:
        """Record the master's fixed pose for ``node``; returns True if it was news."""
        held = self.lockdowns.get(node)
        if held is not None and held[1] >= revision:
            return False
        pose = np.asarray(pose, dtype=np.float64)
        self.lockdowns[node] = (pose.copy(), revision)
        if self.honour_lockdowns:
            if node not in self.graph:
                self._add_node(node, pose)
            self.graph.set_fixed(node, pose)
            self._touched.add(node)
            self.version += 1
            self._settle()
        return True

    # --- queries --------------------------------------------------------------------------

    def poses(self) -> dict[SubmapId, np.ndarray]:
        return self.graph.poses()

    def nodes(self) -> list[SubmapId]:
        return list(self.graph.poses())

    def take_touched(self) -> set | None:
        """The nodes placed, constrained or fixed since the last call (what a local update must
        re-solve around), or None after a change that needs a full solve (an operator switch);
        the record starts afresh."""
        touched = None if self._touched_all else self._touched
        self._touched, self._touched_all = set(), False
        return touched

    def pending_edges(self) -> list[str]:
        """Edges still waiting for one of their submaps to be placed."""
        return list(self._pending)

    def edge_list(self) -> list[tuple[str, str, SubmapId, SubmapId]]:
        """``(id, kind, frm, to)`` of every relative edge in the graph (for pictures, queries)."""
        return [(r.id, r.kind, r.frm, r.to) for eid, r in self.relatives.items()
                if eid in self._placed_edges]

    # --- placement ------------------------------------------------------------------------

    def _add_node(self, key: Hashable, pose: np.ndarray) -> None:
        self.graph.add_node(key, pose)
        self.graph.add_prior(key, pose, GAUGE_INFORMATION, kind="gauge", edge_id=f"gauge:{key}")
        self._touched.add(key)
        held = self.lockdowns.get(key)  # type: ignore[arg-type]
        if held is not None and self.honour_lockdowns:
            self.graph.set_fixed(key, held[0])
        self.version += 1

    def _settle(self) -> None:
        """Place every waiting edge whose ends can be placed; repeat until nothing moves.

        A submap known only by its grid (no prior, no edge, no lockdown yet) stays unplaced: a
        guess would be meaningless and could trap the optimiser. The exception is the agent's own
        first submap (seq 0) on a robot, placed at the origin when its grid is made unplaced.
        """
        progress = True
        while progress and self._pending:
            progress = False
            for eid, rel in list(self._pending.items()):
                has_i, has_j = rel.frm in self.graph, rel.to in self.graph
                if not (has_i or has_j):
                    continue
                z = np.asarray(rel.z, dtype=np.float64)
                if not has_j:
                    self._add_node(rel.to, compose(self.graph.pose(rel.frm), z))
                elif not has_i:
                    self._add_node(rel.frm, compose(self.graph.pose(rel.to), inverse(z)))
                self.graph.add_edge(rel.frm, rel.to, z,
                                    np.asarray(rel.information, dtype=np.float64),
                                    kind=rel.kind, edge_id=eid)
                self._placed_edges.add(eid)
                self._touched.update((rel.frm, rel.to))
                del self._pending[eid]
                self.version += 1
                progress = True
