"""The Gaussian prior on a relative pose, from what the pose graph already knows.

Two sources:

- where the graph joins the two submaps (one component, or both anchored in the fleet frame by
  priors or fixed nodes), the optimiser's current poses and ``relative_covariance``;
- else a depth-limited recursive search through the existing constraints from the target to
  the source, composing relative poses and propagating covariances along each path (paper
  III-D-3).

The graph's is taken whenever there is one: its covariance is the marginal over every
constraint, never wider than one path's (on `bench scale`'s fleet at 1000 and 3000 submaps it
was the more certain of the two for each of the 63 pairs that had both, its determinant 2-8x
smaller), so the path search is not paid for (docs/matcher.md). With neither, the prior is
flat around the relative pose of the current estimates: the matcher then searches its whole
window with no preference.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Hashable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from agent.geometry import compose, inverse, relative
from agent.mapbuilder.matcher.gaussian import PosePrior


@dataclass(frozen=True)
class PriorOptions:
    max_depth: int = 6  # constraints in a path
    max_expansions: int = 5000  # bounds the recursion on dense graphs
    min_sigma_m: float = 0.05  # keep a prior from being sharper than a cell or two
    min_sigma_deg: float = 0.5


def compose_with_covariance(a: NDArray, cov_a: NDArray, b: NDArray, cov_b: NDArray
                            ) -> tuple[NDArray, NDArray]:
    """``a (+) b`` and its first-order covariance (independent a and b)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    ja = np.array([[1.0, 0.0, -s * b[0] - c * b[1]], [0.0, 1.0, c * b[0] - s * b[1]],
                   [0.0, 0.0, 1.0]])
    jb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return compose(a, b), ja @ cov_a @ ja.T + jb @ cov_b @ jb.T


def inverse_with_covariance(a: NDArray, cov: NDArray) -> tuple[NDArray, NDArray]:
    """``inverse(a)`` and its first-order covariance."""
    c, s = np.cos(a[2]), np.sin(a[2])
    x, y = a[0], a[1]
    j = np.array([[-c, -s, s * x - c * y], [s, -c, c * x + s * y], [0.0, 0.0, -1.0]])
    return inverse(a), j @ cov @ j.T


@dataclass
class GraphIndex:
    """What the prior search reads from a graph, built once per matching cycle: adjacency
    ``node -> [(other, z seen from node, covariance)]`` and the nodes with a unary prior."""

    adjacency: dict[Hashable, list]
    anchored: set
    _flat: dict[Hashable, list] | None = field(default=None, repr=False, compare=False)
    _edge_ids: list | None = field(default=None, repr=False, compare=False)
    _keys: list | None = field(default=None, repr=False, compare=False)
    _rows: dict | None = field(default=None, repr=False, compare=False)
    """What was indexed (for ``index_graph``'s incremental update): edge ids, nodes, rows."""

    def flat(self) -> dict[Hashable, list]:
        """The adjacency with plain floats, ``(other, (x, y, theta), (c00, c01, c02, c11,
        c12, c22))``, for the path search's scalar arithmetic (made once per index)."""
        if self._flat is None:
            u = [0, 0, 0, 1, 1, 2]
            v = [0, 1, 2, 1, 2, 2]
            self._flat = {
                k: [(o, tuple(np.asarray(z, dtype=float).tolist()),
                     tuple(np.asarray(c, dtype=float)[u, v].tolist())) for o, z, c in lst]
                for k, lst in self.adjacency.items()}
        return self._flat


def index_graph(graph, previous: GraphIndex | None = None) -> GraphIndex:
    """The index of ``graph``, from its edge arrays in one vectorised pass (thousands of
    constraints every matching cycle); the same values as :func:`_adjacency` per edge.

    ``previous``: the index of an earlier state of the same graph (the last matching pass's
    snapshot). When the graph only grew since (its nodes and relative constraints start with
    the ones indexed then), only the new constraints are indexed, into ``previous``'s lists,
    which then belong to the new index (do not use ``previous`` again)."""
    a = graph.arrays()
    keys = graph.keys()
    anchored = {keys[i] for i in np.unique(a["pi"]).tolist()}
    ids = graph.edge_ids()
    m0 = n0 = 0
    if previous is not None and previous._edge_ids is not None and previous._flat is not None:
        m0, n0 = len(previous._edge_ids), len(previous._keys)
        if not (m0 <= len(ids) and n0 <= len(keys) and ids[:m0] == previous._edge_ids
                and keys[:n0] == previous._keys
                and all(np.array_equal(a[k][:m0], v) for k, v in previous._rows.items())):
            m0 = n0 = 0
    ei, ej = a["ei"][m0:].tolist(), a["ej"][m0:].tolist()
    z = np.array(a["ez"][m0:], dtype=np.float64)
    info = np.array(a["einfo"][m0:], dtype=np.float64)
    try:
        cov = np.linalg.inv(info) if len(ei) else info
    except np.linalg.LinAlgError:  # a singular information: the per-edge path skips it
        return GraphIndex(_adjacency(graph), anchored)
    c, s = np.cos(z[:, 2]), np.sin(z[:, 2])
    x, y = z[:, 0], z[:, 1]
    j = np.zeros((len(ei), 3, 3))
    j[:, 0, 0], j[:, 0, 1], j[:, 0, 2] = -c, -s, s * x - c * y
    j[:, 1, 0], j[:, 1, 1], j[:, 1, 2] = s, -c, c * x + s * y
    j[:, 2, 2] = -1.0
    ci = j @ cov @ j.transpose(0, 2, 1)
    zi = inverse(z) if len(ei) else z
    if m0 or n0:
        adj, flat = previous.adjacency, previous._flat
        for k in keys[n0:]:
            adj[k], flat[k] = [], []
    else:
        adj = {k: [] for k in keys}
        flat = {k: [] for k in keys}
    up = (slice(None), [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
    zl, zil = map(tuple, z.tolist()), map(tuple, zi.tolist())
    cl, cil = map(tuple, cov[up].tolist()), map(tuple, ci[up].tolist())
    for k, (u, v, zk, zik, ck, cik) in enumerate(zip(ei, ej, zl, zil, cl, cil, strict=True)):
        ku, kv = keys[u], keys[v]
        adj[ku].append((kv, z[k], cov[k]))
        adj[kv].append((ku, zi[k], ci[k]))
        flat[ku].append((kv, zk, ck))
        flat[kv].append((ku, zik, cik))
    rows = {k: a[k].copy() for k in ("ei", "ej", "ez", "einfo")}
    return GraphIndex(adj, anchored, flat, ids, keys, rows)


def _adjacency(graph, edges=None) -> dict[Hashable, list]:
    """node -> [(other, z as seen from node, covariance)] over the relative constraints."""
    adj: dict[Hashable, list] = {k: [] for k in graph.keys()}
    for e in (graph.edges() if edges is None else edges):
        if e.key_j is None:
            continue
        try:
            cov = np.linalg.inv(e.information)
        except np.linalg.LinAlgError:
            continue
        adj[e.key_i].append((e.key_j, e.z, cov))
        zi, ci = inverse_with_covariance(e.z, cov)
        adj[e.key_j].append((e.key_i, zi, ci))
    return adj


def path_prior(graph, target: Hashable, source: Hashable, options: PriorOptions | None = None,
               index: GraphIndex | None = None) -> PosePrior | None:
    """The most certain composition of constraints along a path target -> ... -> source of at
    most ``max_depth`` constraints (``None`` if no such path). A depth-first search bounded by
    ``max_expansions`` visits, on plain floats (:func:`_search_paths`): neighbours in
    adjacency order, a branch cut where its covariance is already no more certain than the
    best path."""
    opt = options or PriorOptions()
    adj = (index or index_graph(graph)).flat()
    if target not in adj or source not in adj or opt.max_expansions <= 0:
        return None
    if target == source:
        best = (0.0, (0.0, 0.0, 0.0), (0.0,) * 6)
    else:
        best = _search_paths(adj, target, source, opt.max_depth, opt.max_expansions - 1)
    if best is None:
        return None
    c00, c01, c02, c11, c12, c22 = best[2]
    cov = np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])
    return PosePrior(np.array(best[1]), _floored(cov, opt), source="path")


def _search_paths(adj: dict, target: Hashable, source: Hashable, max_depth: int, budget: int
                  ) -> tuple[float, tuple, tuple] | None:
    """The search of :func:`path_prior` from ``target`` (already visited), with an explicit
    stack instead of recursion: ``budget`` more visits, each reaching a node (the source, a
    node at ``max_depth``, or one whose neighbours are then tried in order).

    Poses are ``(x, y, theta)`` and symmetric covariances their upper triangles ``(c00, c01,
    c02, c11, c12, c22)``: each step is :func:`compose_with_covariance`'s first-order
    propagation and the determinant written out on floats, since these thousands of small
    steps are the search's time (3x3 NumPy products cost several times more)."""
    if max_depth <= 0:
        return None
    best: tuple[float, tuple, tuple] | None = None
    seen = {target}
    stack = [(iter(adj[target]), (0.0, 0.0, 0.0), (0.0,) * 6)]
    path = [target]
    pi, tau = math.pi, 2.0 * math.pi
    cos, sin = math.cos, math.sin
    while stack:
        it, z, cov = stack[-1]
        ax, ay, at = z
        a00, a01, a02, a11, a12, a22 = cov
        c, s = cos(at), sin(at)
        cc, ss, cs = c * c, s * s, c * s
        for other, ze, ce in it:
            if other in seen:
                continue
            bx, by, bt = ze
            b00, b01, b02, b11, b12, b22 = ce
            p, q = -s * bx - c * by, c * bx - s * by
            m00 = a00 + 2 * p * a02 + p * p * a22 + cc * b00 - 2 * cs * b01 + ss * b11
            m01 = a01 + p * a12 + q * a02 + p * q * a22 + cs * b00 + (cc - ss) * b01 - cs * b11
            m02 = a02 + p * a22 + c * b02 - s * b12
            m11 = a11 + 2 * q * a12 + q * q * a22 + ss * b00 + 2 * cs * b01 + cc * b11
            m12 = a12 + q * a22 + s * b02 + c * b12
            m22 = a22 + b22
            d2 = (m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02)
                  + m02 * (m01 * m12 - m11 * m02))
            if best is not None and d2 >= best[0]:
                continue  # covariance only grows along a path
            z2 = (ax + c * bx - s * by, ay + s * bx + c * by, pi - (pi - (at + bt)) % tau)
            c2 = (m00, m01, m02, m11, m12, m22)
            if budget <= 0:
                return best  # no visit is left: nothing can change the best any more
            budget -= 1
            if other == source:
                if best is None or d2 < best[0]:
                    best = (d2, z2, c2)
                continue
            if len(stack) == max_depth:
                continue
            seen.add(other)
            path.append(other)
            stack.append((iter(adj[other]), z2, c2))
            break
        else:
            stack.pop()
            seen.discard(path.pop())
    return best


def _floored(cov: NDArray, opt: PriorOptions) -> NDArray:
    return cov + np.diag([opt.min_sigma_m**2, opt.min_sigma_m**2,
                          np.radians(opt.min_sigma_deg) ** 2])


@dataclass(frozen=True)
class Components:
    """The pieces of a graph over its relative constraints (unary priors join nothing):
    ``label[i]`` of node ``i`` (numbered in the order of each piece's first node), and which
    pieces hold a unary prior (``by_prior``) or a fixed node (``by_fixed``)."""

    version: int
    label: NDArray[np.int64]
    by_prior: NDArray[np.bool_]
    by_fixed: NDArray[np.bool_]

    def of(self, graph) -> dict[Hashable, int]:
        return dict(zip(graph.keys(), self.label.tolist(), strict=True))


_COMPONENTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def components_of(graph) -> Components:
    """:class:`Components` of ``graph``, from its edge arrays in one vectorised pass, kept
    (weakly) while the graph's structure is unchanged: a matching pass asks for every pair."""
    cached = _COMPONENTS.get(graph)
    if cached is not None and cached.version == graph.structure_version:
        return cached
    a, n = graph.arrays(), len(graph)
    adj = sp.coo_matrix((np.ones(len(a["ei"])), (a["ei"], a["ej"])), shape=(n, n))
    ncomp, label = connected_components(adj, directed=False)
    first = np.full(ncomp, n, dtype=np.int64)
    np.minimum.at(first, label, np.arange(n))
    rank = np.empty(ncomp, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(ncomp)
    label = rank[label].astype(np.int64)
    by_prior = np.zeros(ncomp, dtype=bool)
    by_prior[label[a["pi"]]] = True
    by_fixed = np.zeros(ncomp, dtype=bool)
    by_fixed[label[a["fixed"]]] = True
    out = Components(graph.structure_version, label, by_prior, by_fixed)
    _COMPONENTS[graph] = out
    return out


def joined(graph, a: Hashable, b: Hashable) -> bool:
    """True when the graph fixes the relative pose of a and b: one component, or both
    components anchored (a unary prior or a fixed node in each; :func:`components_of`)."""
    comp = components_of(graph)
    ca, cb = comp.label[graph._idx(a, "joined")], comp.label[graph._idx(b, "joined")]
    if ca == cb:
        return True
    anchored = comp.by_prior | comp.by_fixed
    return bool(anchored[ca] and anchored[cb])


def graph_prior(graph, target: Hashable, source: Hashable,
                options: PriorOptions | None = None) -> PosePrior | None:
    """The optimiser's estimate: relative pose of the current poses and ``relative_covariance``
    (``None`` when the graph does not join the two)."""
    from agent.mapbuilder.optimizer import GraphError, relative_covariance

    opt = options or PriorOptions()
    if not joined(graph, target, source):
        return None
    try:
        cov = relative_covariance(graph, target, source)
    except GraphError:
        return None
    if not np.isfinite(cov).all() or np.linalg.eigvalsh(cov).min() < 0:
        return None
    return PosePrior(relative(graph.pose(target), graph.pose(source)), _floored(cov, opt),
                     source="graph")


def relative_pose_prior(graph, target: Hashable, source: Hashable,
                        options: PriorOptions | None = None,
                        index: GraphIndex | None = None) -> PosePrior:
    """The matcher's prior on ``relative(x_target, x_source)`` (see the module docstring);
    pass ``index`` (:func:`index_graph`) when asking about many pairs of one graph."""
    found = graph_prior(graph, target, source, options)
    if found is None:
        found = path_prior(graph, target, source, options, index or index_graph(graph))
    if found is None:
        return PosePrior(relative(graph.pose(target), graph.pose(source)), None, source="poses")
    return found
