"""Marginal and relative covariances of optimised poses, from selected columns of H^-1.

The covariance of the free poses at the optimum is the inverse of the Gauss-Newton Hessian
``H = J^T Omega J``. Inverting H is O(n^3) and dense; instead we factorise the sparse H once and
solve for the 3 (or 6) columns of the identity that belong to the nodes asked about, which costs
one factorisation plus a few triangular solves. Held nodes (fixed, or the gauge node of an
unanchored component) have zero covariance: every other covariance is relative to them.
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.optimizer.graph import GraphError, PoseGraph
from agent.mapbuilder.optimizer.spa import _Objective
from agent.mapbuilder.optimizer.system import build_pattern, factorize


def _joint_covariance(graph: PoseGraph, keys: list[Hashable]) -> NDArray:
    """The ``(3k, 3k)`` joint covariance of ``keys`` at the graph's current poses."""
    idx = [graph._idx(k, "covariance") for k in keys]
    arrays = graph.arrays()
    pat = build_pattern(arrays, graph.structure_version)
    out = np.zeros((3 * len(keys), 3 * len(keys)))
    blocks = pat.pos[idx]
    live = np.flatnonzero(blocks >= 0)
    if len(live) == 0:
        return out
    obj = _Objective(arrays, pat.e_act, pat.p_act)
    data = obj.linearize(pat, np.ascontiguousarray(arrays["poses"].T)).hessian
    try:
        lu = factorize(pat, data)
    except RuntimeError as exc:
        raise GraphError(f"covariance: the Hessian is singular ({exc})") from None
    cols = (3 * blocks[live][:, None] + np.arange(3)[None, :]).reshape(-1)
    rhs = np.zeros((pat.size, len(cols)))
    rhs[cols, np.arange(len(cols))] = 1.0
    sol = lu.solve(rhs)[cols]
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
