"""Validation of a proposed match before acceptance (paper III-D-3, last paragraph).

The graph is cut to the neighbourhood of the two submaps (two constraints deep), optimised as it
is, then optimised again with the proposed constraint. The neighbourhood's boundary is left free
(unless the master fixed it): held at its current estimate, a cross-robot match would have to
bend the odometry to absorb the ~GPS-sized error of the current relative estimate, which is
exactly what the match is there to correct. Free, the two pieces move as near-rigid bodies and
only a match that contradicts their priors or their own constraints raises the error. When the sum
of the constraint errors (chi-square) rises by more than a factor, the match contradicts what
the graph already knows and is rejected. Rejections are counted by reason.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Hashable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.prior import joined


@dataclass(frozen=True)
class ValidationOptions:
    """``max_error_ratio``: allowed factor of rise in the error sum; ``slack_per_edge``: chi-square
    allowance per constraint so a near-zero baseline does not reject every match; ``depth``:
    neighbourhood depth (the paper's 2)."""

    depth: int = 2
    free_boundary: bool = True
    max_error_ratio: float = 2.0
    slack_per_edge: float = 1.0
    max_new_edge_chi2: float | None = None  # optional cap on the new constraint's own error

    def __post_init__(self) -> None:
        if self.depth < 1 or self.max_error_ratio < 1 or self.slack_per_edge < 0:
            raise ValueError("ValidationOptions: depth >= 1, max_error_ratio >= 1, "
                             "slack_per_edge >= 0")


@dataclass(frozen=True)
class ValidationResult:
    accepted: bool
    reason: str
    error_before: float
    error_after: float
    new_edge_error: float
    edges: int
    constrained: bool  # False: nothing in the graph could contradict the match
    seconds: float


@dataclass
class RejectionCounts:
    """Counts of outcomes by reason (``accepted`` included), for reports and benchmarks."""

    counts: Counter = field(default_factory=Counter)

    def add(self, reason: str) -> None:
        self.counts[reason.split(" ")[0]] += 1

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


class MatchValidator:
    def __init__(self, options: ValidationOptions | None = None, optimizer=None) -> None:
        from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions

        self.options = options or ValidationOptions()
        self.optimizer = optimizer or SpaOptimizer(SpaOptions(max_iterations=20))

    def validate(self, graph, target: Hashable, source: Hashable, z: NDArray[np.float64],
                 information: NDArray[np.float64]) -> ValidationResult:
        """Test ``target -> source`` with measurement ``z`` on a copy of the neighbourhood."""
        from agent.mapbuilder.optimizer import GraphError

        start = time.perf_counter()
        o = self.options
        for key in (target, source):
            if key not in graph:
                raise ValueError(f"validate: submap {key!r} is not in the pose graph")
        sub = graph.neighbourhood([target, source], o.depth)
        if o.free_boundary:
            for key in sub.keys():
                if sub.is_fixed(key) and not graph.is_fixed(key):
                    sub.unfix(key)
        constrained = joined(sub, target, source)
        try:
            self.optimizer.optimize(sub)
            before = float(sum(sub.edge_errors().values()))
            eid = sub.add_edge(target, source, np.asarray(z, dtype=np.float64),
                               np.asarray(information, dtype=np.float64), kind="match")
            self.optimizer.optimize(sub)
        except GraphError as exc:
            return ValidationResult(False, f"invalid_constraint ({exc})", np.nan, np.nan, np.nan,
                                    0, constrained, time.perf_counter() - start)
        errors = sub.edge_errors()
        after = float(sum(errors.values()))
        new = float(errors[eid])
        n = len(errors)
        limit = o.max_error_ratio * before + o.slack_per_edge * n
        if not np.isfinite(after):
            reason = "optimizer_failed"
        elif after > limit:
            reason = f"error_rise ({after:.1f} > {limit:.1f})"
        elif o.max_new_edge_chi2 is not None and new > o.max_new_edge_chi2:
            reason = f"constraint_error ({new:.1f} > {o.max_new_edge_chi2})"
        else:
            reason = "accepted"
        return ValidationResult(reason == "accepted", reason, before, after, new, n, constrained,
                                time.perf_counter() - start)
