"""The first loop closure between two pieces of the map needs more evidence than the others.

Why: validation (``validation.py``) asks whether a match contradicts the constraints near its two
submaps. Between two robots that no relative constraint joins yet, nothing near them can: the
pieces are free to move as rigid bodies, held only by GPS priors (weak, and often absent
indoors). A look-alike place - the small scenario's two identical rooms 11.5 m apart, a row of
equal offices - then passes validation and drags a whole robot's map onto the wrong place, and
every later match between the two follows the wrong placement. So a match that would *join* two
components of the graph (over relative constraints: odometry, matches, operator relatives) is
accepted only if

1. when both pieces are anchored in the fleet frame (GPS priors or fixed nodes), it agrees with
   the anchored estimate of their relative pose within the combined uncertainty (a chi-square
   gate on the innovation, with the graph's ``relative_covariance`` plus the match's own), and
2. a second, independent match (another source submap) between the same two components implies
   the same correction of one piece onto the other within ``agree_m`` / ``agree_deg`` (and,
   with ``min_evidence``, the agreeing matches' scores sum to at least that: a pair of weak
   matches waits for a third),
   compared where the corrections act: at the moved piece's submaps that the two matches
   touch (``disagreement``). Compared as graph-frame transforms, a rotation difference would
   read as a translation scaled by the distance from the graph origin (a piece parked far from
   it turns 0.01 deg into metres, and a piece near it hides a real offset).

An optional last check (``offer``'s ``confirm``) may veto an agreeing pair: the replay pipeline
(``agent/replay/pipeline.py``) holds its joins of robots in unknown frames in this gate and
vetoes pairs whose alignment puts the source robot's walls on space the other robot saw free.

A held match waits (bounded list) for its mate; once the components are joined by anything
else, held matches are dropped (ordinary validation then applies to new ones). Pure
computation on a pose graph: no I/O.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, inverse, relative, wrap_angle
from agent.mapbuilder.matcher.prior import components_of


@dataclass(frozen=True)
class JoinOptions:
    """``gate_chi2``: chi-square bound (3 dof; 16.27 = 99.9 %) of rule 1; ``agree_m`` /
    ``agree_deg``: how closely two joining matches must agree (rule 2); ``max_pending``: held
    matches kept (the oldest is dropped first); ``require_agreement``: rule 2 on (rule 1 always
    applies when anchored); ``fixed_nodes_anchor``: a fixed node anchors its piece in the fleet
    frame (the runtime's lockdowns). Off where a fixed node is only a piece's arbitrary gauge
    (the replay parks each robot in its own unknown frame): there is no estimate to gate on."""

    gate_chi2: float = 16.27
    agree_m: float = 0.5
    agree_deg: float = 3.0
    max_pending: int = 64
    require_agreement: bool = True
    fixed_nodes_anchor: bool = True
    min_evidence: float = 0.0
    """Rule 2 also needs the agreeing matches' scores to sum to at least this: agreeing matches
    whose sum falls short are all held until another agreeing one tops them up (0: any two)."""

    def __post_init__(self) -> None:
        if not (self.gate_chi2 > 0 and self.agree_m > 0 and self.agree_deg > 0
                and self.max_pending >= 1 and self.min_evidence >= 0):
            raise ValueError("JoinOptions: gate_chi2, agree_m, agree_deg > 0; max_pending >= 1; "
                             "min_evidence >= 0")


@dataclass(frozen=True, eq=False)
class Candidate:
    """A validated match ``target -> source`` (``z`` in the target's frame); equal only to
    itself (two tries of one pair are two candidates)."""

    target: Hashable
    source: Hashable
    z: NDArray[np.float64]
    information: NDArray[np.float64]
    score: float


@dataclass
class JoinCounts:
    """What the gate did, by outcome (for reports)."""

    same_component: int = 0
    held: int = 0
    joined: int = 0
    gated: int = 0
    vetoed: int = 0
    dropped: int = 0


@dataclass
class JoinGate:
    """Holds joining matches until a second one agrees (see the module docstring)."""

    options: JoinOptions = field(default_factory=JoinOptions)
    pending: list[Candidate] = field(default_factory=list)
    counts: JoinCounts = field(default_factory=JoinCounts)

    def offer(self, graph, cand: Candidate,
              confirm: Callable[[Candidate, Candidate], bool] | None = None
              ) -> list[Candidate]:
        """The matches to accept now: ``[cand]`` when it joins nothing new, ``[mate, cand]``
        when it agrees with a held one (``[*mates, cand]`` with every agreeing one where
        ``min_evidence`` is set and their scores reach it; ``confirm(best mate, cand)``, if
        given, must approve), ``[]`` when it is held, fails the gate or is vetoed (a vetoed
        ``cand`` is dropped; its mates stay held for a better partner)."""
        comp = _Pieces(graph)
        self._prune(comp)
        ct, cs = comp.get(cand.target), comp.get(cand.source)
        if ct is None or cs is None or ct == cs:
            self.counts.same_component += 1
            return [cand]
        if not self._consistent_with_anchors(graph, cand):
            self.counts.gated += 1
            return []
        if not self.options.require_agreement:
            self.counts.joined += 1
            return [cand]
        mates = self._agreeing(graph, cand, comp, ct, cs)
        if mates and cand.score + sum(m.score for m in mates) >= self.options.min_evidence:
            if confirm is not None and not confirm(mates[0], cand):
                self.counts.vetoed += 1
                return []
            for mate in mates:
                self.pending.remove(mate)
            self.counts.joined += 1
            return [*mates, cand]
        self.pending.append(cand)
        self.counts.held += 1
        if len(self.pending) > self.options.max_pending:
            self.pending.pop(0)
            self.counts.dropped += 1
        return []

    def _agreeing(self, graph, cand: Candidate, comp: _Pieces, ct: int, cs: int
                  ) -> list[Candidate]:
        """Held matches from other sources between the same two pieces that agree with
        ``cand`` (``disagreement`` within ``agree_m`` / ``agree_deg``): the first one, or, with
        ``min_evidence``, every one, best score first."""
        limit_rad = np.radians(self.options.agree_deg)
        out = []
        for mate in self.pending:
            if mate.source == cand.source or {comp.get(mate.target), comp.get(mate.source)} != {
                    ct, cs}:
                continue
            m, rad = disagreement(graph, cand, mate,
                                  other_moves_back=comp.get(mate.source) != cs)
            if m <= self.options.agree_m and rad <= limit_rad:
                out.append(mate)
                if self.options.min_evidence <= 0:
                    break
        return sorted(out, key=lambda c: -c.score)

    def _prune(self, comp: _Pieces) -> None:
        """Forget held matches whose pieces were joined meanwhile (or left the graph)."""
        keep = []
        for c in self.pending:
            a, b = comp.get(c.target), comp.get(c.source)
            if a is None or b is None or a == b:
                self.counts.dropped += 1
                continue
            keep.append(c)
        self.pending = keep

    def _consistent_with_anchors(self, graph, cand: Candidate) -> bool:
        """Rule 1: within the gate of the fleet-frame estimate when both pieces are anchored
        (a piece with no prior and no fixed node has no estimate to contradict)."""
        from agent.mapbuilder.optimizer import GraphError, relative_covariance

        comp = components_of(graph)
        anchored = comp.by_prior | (comp.by_fixed if self.options.fixed_nodes_anchor else False)
        ct = comp.label[graph._idx(cand.target, "join")]
        cs = comp.label[graph._idx(cand.source, "join")]
        if not (anchored[ct] and anchored[cs]):
            return True
        try:
            cov = relative_covariance(graph, cand.target, cand.source)
            match_cov = np.linalg.inv(np.asarray(cand.information, dtype=np.float64))
        except (GraphError, np.linalg.LinAlgError):
            return True
        predicted = relative(graph.pose(cand.target), graph.pose(cand.source))
        r = np.asarray(cand.z, dtype=np.float64) - predicted
        r[2] = wrap_angle(r[2])
        s = cov + match_cov
        try:
            chi2 = float(r @ np.linalg.solve(s, r))
        except np.linalg.LinAlgError:
            return True
        return bool(np.isfinite(chi2) and chi2 <= self.options.gate_chi2)


class _Pieces:
    """The component of a node by its key, read from :func:`components_of`'s labels (one
    lookup per question: a GCS's graph has thousands of nodes, an offer asks about a few)."""

    def __init__(self, graph) -> None:
        self._rows = graph._index
        self._label = components_of(graph).label

    def get(self, key: Hashable) -> int | None:
        row = self._rows.get(key)
        return None if row is None else int(self._label[row])


def components(graph) -> dict[Hashable, int]:
    """Component number of every node over the relative constraints (unary priors join
    nothing), numbered in the order of each component's first node (``components_of``,
    vectorised and kept while the graph's structure is unchanged)."""
    return components_of(graph).of(graph)


def strongest_per_piece(proposals: Iterable[Candidate], piece: Callable[[Hashable], Hashable]
                        ) -> list[Candidate]:
    """Of one source submap's proposals, the best-scoring one to each piece (``piece`` of its
    target), best first. Where the scene repeats, a source proposes look-alikes beside the right
    match, and a weaker one of them could find a mate its source's best disagrees with: the
    source speaks once per piece, by its best (docs/replay.md, "A source speaks by its best
    proposal")."""
    best: dict[Hashable, Candidate] = {}
    for c in proposals:
        k = piece(c.target)
        if k not in best or c.score > best[k].score:
            best[k] = c
    return sorted(best.values(), key=lambda c: -c.score)


def alignment(graph, target: Hashable, source: Hashable, z: NDArray[np.float64]
              ) -> NDArray[np.float64]:
    """The graph-frame transform that moves ``source``'s piece to where the match ``z``
    (the source's pose in the target's frame) puts it. Shared with the replay pipeline."""
    placed = compose(graph.pose(target), np.asarray(z, dtype=np.float64))
    return compose(placed, inverse(graph.pose(source)))


def disagreement(graph, a: Candidate, b: Candidate, other_moves_back: bool = False
                 ) -> tuple[float, float]:
    """How far apart (m, rad; the worse of two places) the corrections that matches ``a`` and
    ``b`` imply for ``a.source``'s piece are, measured where they act: at ``a.source`` and at
    ``b``'s submap in that piece (``b.source``; ``b.target`` when ``other_moves_back``, i.e.
    ``b``'s source lies in ``a.target``'s piece and ``b`` moves that one: its correction is
    then inverted). Both corrections come from the current graph, so an optimisation since a
    match was held is accounted for.

    Why not compare the two graph-frame transforms directly: a rotation difference ``dtheta``
    between them moves a submap at distance ``r`` from the graph origin by ``r * dtheta``, so
    the transforms' translation difference depends on where the origin happens to be (10 km
    away, 0.01 deg reads as 1.7 m), not on how differently the two place the piece."""
    align_a = alignment(graph, a.target, a.source, a.z)
    align_b = alignment(graph, b.target, b.source, b.z)
    at_b = b.source
    if other_moves_back:
        align_b, at_b = inverse(align_b), b.target
    worst_m = worst_rad = 0.0
    for sid in (a.source, at_b):
        at = graph.pose(sid)
        d = relative(compose(align_a, at), compose(align_b, at))
        worst_m = max(worst_m, float(np.hypot(d[0], d[1])))
        worst_rad = max(worst_rad, abs(float(wrap_angle(d[2]))))
    return worst_m, worst_rad
