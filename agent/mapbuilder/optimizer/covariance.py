"""Marginal and relative covariances of optimised poses, from selected columns of H^-1.

The covariance of the free poses at the optimum is the inverse of the Gauss-Newton Hessian
``H = J^T Omega J``. Inverting H is O(n^3) and dense; instead we factorise the sparse H once and
solve for the 3 (or 6) columns of the identity that belong to the nodes asked about, which costs
one factorisation plus a few triangular solves; the factorisation is kept for later calls on
the same graph while its structure and poses are unchanged. Held nodes (fixed, or the gauge
node of an unanchored component) have zero covariance: every other covariance is relative to
them.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from collections.abc import Hashable

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.optimizer.graph import GraphError, PoseGraph
from agent.mapbuilder.optimizer.spa import _Objective
from agent.mapbuilder.optimizer.system import build_pattern, factorize

COLUMNS_KEPT = 16
"""Solved node columns a factor keeps: a matching pass asks about pairs that share a node (a
new submap against many), and a pair then costs one node's solve instead of two."""


class _Factor:
    """The factorised Hessian of one graph at one set of poses."""

    def __init__(self, graph: PoseGraph) -> None:
        arrays = graph.arrays()
        self.version = graph.structure_version
        self.poses = arrays["poses"].copy()
        self.pat = build_pattern(arrays, graph.structure_version)
        obj = _Objective(arrays, self.pat.e_act, self.pat.p_act)
        data = obj.linearize(self.pat, np.ascontiguousarray(self.poses.T)).hessian
        self.lu = None
        self.columns: OrderedDict[int, NDArray[np.float64]] = OrderedDict()
        """Solved columns of H^-1 by free node block (``COLUMNS_KEPT`` most recent)."""
        if self.pat.nf:
            try:
                self.lu = factorize(self.pat, data)
            except RuntimeError as exc:
                raise GraphError(f"covariance: the Hessian is singular ({exc})") from None

    def column(self, block: int) -> NDArray[np.float64]:
        """The ``(size, 3)`` columns of H^-1 of free node block ``block``."""
        col = self.columns.get(block)
        if col is None:
            rhs = np.zeros((self.pat.size, 3))
            rhs[3 * block + np.arange(3), np.arange(3)] = 1.0
            col = self.columns[block] = self.lu.solve(rhs)
            if len(self.columns) > COLUMNS_KEPT:
                self.columns.popitem(last=False)
        else:
            self.columns.move_to_end(block)
        return col

    def current(self, graph: PoseGraph) -> bool:
        return (self.version == graph.structure_version
                and np.array_equal(self.poses, graph.arrays()["poses"]))


# The matcher asks for many pairs of one graph between optimisations: keep the last factor of
# each graph (weakly, so graphs are not kept alive) and reuse it while structure and poses are
# unchanged.
_FACTORS: weakref.WeakKeyDictionary[PoseGraph, _Factor] = weakref.WeakKeyDictionary()


def _factor_for(graph: PoseGraph) -> _Factor:
    f = _FACTORS.get(graph)
    if f is None or not f.current(graph):
        f = _FACTORS[graph] = _Factor(graph)
    return f


def _joint_covariance(graph: PoseGraph, keys: list[Hashable]) -> NDArray:
    """The ``(3k, 3k)`` joint covariance of ``keys`` at the graph's current poses."""
    idx = [graph._idx(k, "covariance") for k in keys]
    out = np.zeros((3 * len(keys), 3 * len(keys)))
    f = _factor_for(graph)
    blocks = f.pat.pos[idx]
    live = np.flatnonzero(blocks >= 0)
    if len(live) == 0:
        return out
    cols = (3 * blocks[live][:, None] + np.arange(3)[None, :]).reshape(-1)
    sol = np.concatenate([f.column(int(b)) for b in blocks[live]], axis=1)[cols]
    sel = (3 * live[:, None] + np.arange(3)[None, :]).reshape(-1)
    out[np.ix_(sel, sel)] = 0.5 * (sol + sol.T)
    return out


def marginal_covariance(graph: PoseGraph, key: Hashable) -> NDArray[np.float64]:
    """Covariance ``(3, 3)`` of the pose of ``key`` (x, y, theta in the fleet frame)."""
    return _joint_covariance(graph, [key])


def relative_covariance(graph: PoseGraph, key_i: Hashable, key_j: Hashable) -> NDArray[np.float64]:
    """Covariance ``(3, 3)`` of ``relative(x_i, x_j)``, the pose of j in the frame of i.

    First-order propagation of the joint covariance of the two poses through the Jacobians of
    ``relative``; this is what the matcher uses as the search window of a prior.
    """
    joint = _joint_covariance(graph, [key_i, key_j])
    xi, xj = graph.pose(key_i), graph.pose(key_j)
    c, s = np.cos(xi[2]), np.sin(xi[2])
    dx, dy = xj[0] - xi[0], xj[1] - xi[1]
    rt = np.array([[c, s], [-s, c]])
    jac = np.zeros((3, 6))
    jac[:2, :2] = -rt
    jac[:2, 2] = [-s * dx + c * dy, -c * dx - s * dy]
    jac[2, 2] = -1.0
    jac[:2, 3:5] = rt
    jac[2, 5] = 1.0
    cov = jac @ joint @ jac.T
    return 0.5 * (cov + cov.T)
