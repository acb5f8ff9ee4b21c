"""The sparse normal equations of the free poses: pattern, ordering and vectorised assembly.

Building the pattern (which blocks of the 3x3-block Hessian are non-zero, where each lands in
the CSC arrays, and a fill-reducing order of the free nodes) costs more than filling it, so it
is computed once per graph structure and reused by every iteration and every later call until a
node, edge or fixed flag changes. Filling is then a few stacked 3x3 products, two ``bincount``
calls and two fancy-index writes, with no sort and no Python loop over edges.

Held nodes (fixed, or the gauge node of a component with no anchor) are not unknowns at all:
their rows and columns are dropped, which holds them exactly and shrinks the system.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import qdldl
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spilu, splu


def gauge_held(n: int, fixed: NDArray, ei: NDArray, ej: NDArray, pi: NDArray) -> NDArray:
    """Nodes to hold: the fixed ones, plus the first node of every component with no anchor.

    A component is anchored when it has a fixed node or a prior; otherwise its absolute pose is
    unobservable (a gauge freedom) and holding its first node removes it without a prior.
    """
    held = fixed.copy()
    if n == 0:
        return held
    adj = sp.coo_matrix((np.ones(len(ei)), (ei, ej)), shape=(n, n))
    ncomp, label = connected_components(adj, directed=False)
    anchored = np.zeros(ncomp, dtype=bool)
    anchored[label[fixed]] = True
    anchored[label[pi]] = True
    if not anchored.all():
        # first node (lowest index) of each component
        first = np.full(ncomp, n, dtype=np.int64)
        np.minimum.at(first, label, np.arange(n))
        held[first[~anchored]] = True
    return held


def _grown_all_anchored(prev: SystemPattern | None, arrays: dict) -> bool:
    """True when the graph only grew since ``prev``, every component was anchored then, and
    every new node is tied (directly or through other new nodes) to an old node, a prior or a
    fixed node. Then nothing needs a gauge node and the component search can be skipped,
    which matters in the 1 Hz incremental cycle.
    """
    if prev is None or arrays["shrinks"] != prev.shrinks:
        return False
    n, m = len(arrays["poses"]), len(arrays["ei"])
    old_n, old_m = len(prev.held), prev.n_edges
    fixed = arrays["fixed"]
    if n < old_n or m < old_m or not np.array_equal(prev.held, fixed[:old_n]):
        return False
    if n == old_n:
        return True
    anchored = np.zeros(n, dtype=bool)
    anchored[:old_n] = True
    anchored |= fixed
    anchored[arrays["pi"][prev.n_priors :]] = True
    ei, ej = arrays["ei"][old_m:], arrays["ej"][old_m:]
    for _ in range(4):  # new nodes reached through chains of new edges
        if anchored[old_n:].all():
            return True
        anchored[ej[anchored[ei]]] = True
        anchored[ei[anchored[ej]]] = True
    return bool(anchored[old_n:].all())


def fill_reducing_order(nf: int, u: NDArray, v: NDArray) -> NDArray:
    """Rank of each free node in a minimum-degree order of the block graph (u[k]-v[k] edges).

    Ordering the 3x3 blocks instead of the 3n scalar unknowns is nine times smaller and gives
    the same fill; SuperLU's multiple minimum degree on A+A^T does the work.
    """
    if nf <= 2:
        return np.arange(nf)
    off = sp.coo_matrix((np.ones(2 * len(u)), (np.r_[u, v], np.r_[v, u])), shape=(nf, nf))
    a = off.tocsc()
    a.data[:] = -1.0
    deg = -np.asarray(a.sum(axis=0)).ravel()
    a = (a + sp.diags(deg + 1.0)).tocsc()
    # Only the ordering is wanted: an incomplete factorisation that drops nearly everything
    # computes the same minimum-degree permutation at half the cost of a full one.
    lu = spilu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, drop_tol=0.99,
               fill_factor=1.0, options={"SymmetricMode": True})
    return np.asarray(lu.perm_c, dtype=np.int64)


@dataclass
class SystemPattern:
    """Everything about the normal equations that depends only on the graph structure."""

    version: int
    held: NDArray  # bool per node
    pos: NDArray  # node -> block position in the system, -1 when held
    nf: int
    # active constraints: those touching at least one free node
    e_act: NDArray  # edge slots
    p_act: NDArray  # prior slots
    e_const: NDArray  # edge slots with both ends held
    # assembly maps
    blk_index: NDArray  # bincount index of every element of the (9, C) contribution array
    n_act: int  # number of active edges (contributions are [ii, jj, ij] per edge, then priors)
    swap: NDArray  # active edges whose off-diagonal block is stored transposed
    pos_direct: NDArray
    pos_mirror: NDArray
    off_mask: NDArray  # unique blocks that are off-diagonal
    g_index: NDArray  # bincount index of the (3, 2 n_act + n_priors) gradient contributions
    diag_pos: NDArray
    indices: NDArray
    indptr: NDArray
    n_unique: int
    nnz: int = 0
    grown: bool = False  # built from a previous pattern of a graph that only grew since
    any_swap: bool = False
    e_pos_i: NDArray | None = None  # block position of each active edge's ends (nf = held)
    e_pos_j: NDArray | None = None
    p_pos: NDArray | None = None
    order_base: tuple[int, int] = (0, 0)  # (nodes, edges) when the ordering was computed
    shrinks: int = 0  # the graph's count of removals and unfixes when this was built
    n_edges: int = 0
    n_priors: int = 0
    # LDL^T factor of this pattern's matrices (``factorize_spd``): ordering and symbolic
    # analysis are done on the first call and reused by every later one
    upper: tuple[NDArray, NDArray, NDArray] | None = field(default=None, repr=False)
    ldl: object | None = field(default=None, repr=False)

    @property
    def size(self) -> int:
        return 3 * self.nf


# A reused ordering is recomputed once the graph has grown this much since it was computed.
REORDER_GROWTH = 0.1


def _reuse_order(prev: SystemPattern | None, held: NDArray, m: int) -> NDArray | None:
    """Ranks for the free nodes from ``prev``'s ordering when the graph only grew a little.

    Incremental use adds a submap and a few constraints per cycle; a fresh minimum-degree
    ordering each time costs about as much as the factorisation. Old free nodes keep their
    relative order and new ones go last (they touch the newest part of the graph, which is
    where a minimum-degree order puts them anyway). The order is recomputed once nodes or edges
    have grown by ``REORDER_GROWTH`` since the last full ordering, so fill cannot creep.
    """
    if prev is None:
        return None
    old_n = len(prev.held)
    n = len(held)
    if n < old_n or not np.array_equal(held[:old_n], prev.held):
        return None
    base_n, base_m = prev.order_base
    if n > (1 + REORDER_GROWTH) * base_n or m > (1 + REORDER_GROWTH) * base_m or m < base_m:
        return None
    pos_old = prev.pos
    free = ~held
    ranks = np.empty(int(free.sum()), dtype=np.int64)
    nf_old = prev.nf
    ranks[: nf_old] = pos_old[free[:old_n] & (pos_old >= 0)]
    ranks[nf_old:] = np.arange(nf_old, len(ranks))
    return ranks


def build_pattern(
    arrays: dict[str, NDArray], version: int, previous: SystemPattern | None = None,
    order: bool = True,
) -> SystemPattern:
    """Compute the pattern, ordering and assembly maps for the graph's current structure.

    ``previous`` (the pattern of the same graph before its latest change) lets a graph that
    only grew keep its fill-reducing order; see ``_reuse_order``. ``order=False`` leaves the
    free nodes in their natural order: for systems only ever solved by ``factorize_spd``,
    whose qdldl orders the matrix itself (AMD), the minimum-degree pass would be paid for
    nothing (the covariances' SuperLU factor, with no ordering of its own, needs it).
    """
    n = len(arrays["poses"])
    ei, ej, pi = arrays["ei"], arrays["ej"], arrays["pi"]
    grown = _grown_all_anchored(previous, arrays)
    if grown:
        held = arrays["fixed"].copy()
    else:
        held = gauge_held(n, arrays["fixed"], ei, ej, pi)
    free_nodes = np.flatnonzero(~held)
    nf = len(free_nodes)
    fi, fj = ~held[ei], ~held[ej]
    e_act = np.flatnonzero(fi | fj)
    e_const = np.flatnonzero(~(fi | fj))
    p_act = np.flatnonzero(~held[pi])

    natural = np.full(n, -1, dtype=np.int64)
    natural[free_nodes] = np.arange(nf)
    both = fi & fj
    rank = _reuse_order(previous, held, len(ei)) if order else np.arange(nf)
    if rank is None:
        rank = fill_reducing_order(nf, natural[ei[both]], natural[ej[both]])
        order_base = (n, len(ei))
    else:
        order_base = previous.order_base if order and previous is not None else (n, len(ei))
    pos = np.full(n, -1, dtype=np.int64)
    pos[free_nodes] = rank

    ai, aj = pos[ei[e_act]], pos[ej[e_act]]
    ap = pos[pi[p_act]]
    # Contributions in the order [ii (ma), jj (ma), ij (ma), pp (mp)]. Unique blocks: the nf
    # diagonal ones (id = block position; every free node has one, or it would be a gauge
    # node), then the distinct off-diagonal pairs (lo, hi); n_unique marks "no block".
    has_off = (ai >= 0) & (aj >= 0)
    lo = np.minimum(ai, aj)[has_off]
    hi = np.maximum(ai, aj)[has_off]
    off_lin, off_inv = np.unique(lo * max(nf, 1) + hi, return_inverse=True)
    n_unique = nf + len(off_lin)
    off_id = np.full(len(ai), n_unique, dtype=np.int64)
    off_id[has_off] = nf + off_inv
    blk_inv = np.concatenate([np.where(ai >= 0, ai, n_unique), np.where(aj >= 0, aj, n_unique),
                              off_id, np.where(ap >= 0, ap, n_unique)])
    ar = np.arange(nf)
    ur = np.concatenate([ar, off_lin // max(nf, 1)])
    uc = np.concatenate([ar, off_lin % max(nf, 1)])
    off_mask = np.zeros(n_unique, dtype=bool)
    off_mask[nf:] = True
    # Block CSC: every unique block at (ur, uc), plus the mirror (uc, ur) of off-diagonal ones.
    br = np.concatenate([ur, uc[off_mask]])
    bc = np.concatenate([uc, ur[off_mask]])
    order = np.argsort(bc * max(nf, 1) + br, kind="stable")
    k_of = np.empty(len(order), dtype=np.int64)
    k_of[order] = np.arange(len(order))  # index of each block in the block-CSC order
    cnt = np.bincount(bc, minlength=nf)
    colstart = np.concatenate([[0], np.cumsum(cnt)])
    rank_in_col = k_of - colstart[bc]
    r3 = np.arange(3)
    # scalar position of element (a, b) of block k: 9*colstart + b*3*cnt + 3*rank + a
    base = 9 * colstart[bc] + 3 * rank_in_col
    stride = 3 * cnt[bc]
    pos_all = base[:, None, None] + r3[None, :, None] + r3[None, None, :] * stride[:, None, None]
    pos_direct = pos_all[:n_unique].reshape(-1)
    # mirror block element (a, b) holds S[b, a]: transpose so data[pos_mirror] = S.ravel()
    pos_mirror = pos_all[n_unique:].transpose(0, 2, 1).reshape(-1)
    nnz = 9 * len(br)
    # scalar indices/indptr
    indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * cnt, 3))]).astype(np.int32)
    indices = np.empty(nnz, dtype=np.int32)
    scalar_rows = 3 * br[:, None, None] + r3[None, :, None] + 0 * r3[None, None, :]
    indices[pos_all.reshape(-1)] = np.broadcast_to(scalar_rows, pos_all.shape).reshape(-1)
    dp = pos_all[:nf][:, r3, r3]  # (nf, 3): diagonal block p is unique block p
    g_rows = np.concatenate([ai, aj, ap])
    g_index = np.where(g_rows[None, :] >= 0, 3 * g_rows[None, :] + r3[:, None], 3 * nf)
    blk_index = blk_inv[None, :] * 9 + np.arange(9)[:, None]
    return SystemPattern(
        version=version, held=held, pos=pos, nf=nf, e_act=e_act, p_act=p_act, e_const=e_const,
        blk_index=blk_index.reshape(-1), n_act=len(e_act), swap=(ai > aj) & has_off,
        pos_direct=pos_direct, pos_mirror=pos_mirror,
        off_mask=off_mask, g_index=g_index.reshape(-1), diag_pos=dp.reshape(-1),
        indices=indices, indptr=indptr, n_unique=n_unique, order_base=order_base,
        shrinks=arrays["shrinks"], n_edges=len(ei), n_priors=len(pi), nnz=nnz, grown=grown,
        any_swap=bool(((ai > aj) & has_off).any()),
        e_pos_i=np.where(ai >= 0, ai, nf), e_pos_j=np.where(aj >= 0, aj, nf),
        p_pos=np.where(ap >= 0, ap, nf),
    )


def weighted_jacobians(w_e: NDArray, a_jac: NDArray, b_jac: NDArray, w_p: NDArray,
                       p_jac: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """``W A``, ``W B`` and ``W_p P`` (``(3, 3, m)`` each), shared by gradient and Hessian."""
    return (np.einsum("acm,cbm->abm", w_e, a_jac), np.einsum("acm,cbm->abm", w_e, b_jac),
            np.einsum("acm,cbm->abm", w_p, p_jac))


def assemble_gradient(pat: SystemPattern, wa: NDArray, wb: NDArray, wp: NDArray,
                      r_e: NDArray, r_p: NDArray) -> NDArray:
    """The gradient ``g = J^T W r`` of the free unknowns (``3 nf``)."""
    ma, mp = pat.n_act, r_p.shape[1]
    grads = np.empty((3, 2 * ma + mp))
    np.einsum("cam,cm->am", wa, r_e, out=grads[:, :ma])
    np.einsum("cam,cm->am", wb, r_e, out=grads[:, ma : 2 * ma])
    np.einsum("cam,cm->am", wp, r_p, out=grads[:, 2 * ma :])
    g = np.bincount(pat.g_index, weights=grads.reshape(-1), minlength=pat.size + 1)
    return g[: pat.size]


def assemble_hessian(pat: SystemPattern, a_jac: NDArray, b_jac: NDArray, p_jac: NDArray,
                     wa: NDArray, wb: NDArray, wp: NDArray) -> NDArray:
    """CSC data of ``H = J^T W J`` in the pattern's layout.

    Inputs are structure-of-arrays: Jacobians and weighted Jacobians ``(3, 3, m)``.
    """
    ma, mp = pat.n_act, p_jac.shape[2]
    blocks = np.empty((3, 3, 3 * ma + mp))
    np.einsum("cam,cbm->abm", a_jac, wa, out=blocks[:, :, :ma])
    np.einsum("cam,cbm->abm", b_jac, wb, out=blocks[:, :, ma : 2 * ma])
    h_ij = np.einsum("cam,cbm->abm", a_jac, wb)
    if pat.any_swap:
        h_ij[:, :, pat.swap] = h_ij.transpose(1, 0, 2)[:, :, pat.swap]
    blocks[:, :, 2 * ma : 3 * ma] = h_ij
    np.einsum("cam,cbm->abm", p_jac, wp, out=blocks[:, :, 3 * ma :])
    summed = np.bincount(pat.blk_index, weights=blocks.reshape(-1),
                         minlength=9 * (pat.n_unique + 1))[: 9 * pat.n_unique]
    data = np.empty(pat.nnz)
    data[pat.pos_direct] = summed
    data[pat.pos_mirror] = summed.reshape(-1, 9)[pat.off_mask].reshape(-1)
    return data


def curvature(pat: SystemPattern, a_jac: NDArray, b_jac: NDArray, p_jac: NDArray,
              w_e: NDArray, w_p: NDArray, step: NDArray) -> float:
    """``dx^T H dx = sum_e (J_e dx)^T W_e (J_e dx)`` without assembling H."""
    blocks = np.zeros((3, pat.nf + 1))  # last column: held nodes (no motion)
    blocks[:, : pat.nf] = step.reshape(-1, 3).T
    de = (np.einsum("abm,bm->am", a_jac, blocks[:, pat.e_pos_i])
          + np.einsum("abm,bm->am", b_jac, blocks[:, pat.e_pos_j]))
    dp = np.einsum("abm,bm->am", p_jac, blocks[:, pat.p_pos])
    return float(np.einsum("am,abm,bm->", de, w_e, de) + np.einsum("am,abm,bm->", dp, w_p, dp))


def matrix(pat: SystemPattern, data: NDArray) -> sp.csc_matrix:
    n = pat.size
    return sp.csc_matrix((data, pat.indices, pat.indptr), shape=(n, n))


def factorize(pat: SystemPattern, data: NDArray):
    """Sparse LU of the (already fill-reduced) SPD matrix, without pivoting or reordering."""
    # relax=1, panel_size=4: the fastest for these 3x3-block systems (docs/choices.md)
    return splu(matrix(pat, data), permc_spec="NATURAL", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True}, relax=1, panel_size=4)


def _upper_layout(pat: SystemPattern) -> tuple[NDArray, NDArray, NDArray]:
    """Data positions, row indices and column pointers of the upper triangle (row <= col)."""
    if pat.upper is None:
        n = pat.size
        cols = np.repeat(np.arange(n, dtype=np.int32), np.diff(pat.indptr))
        keep = pat.indices <= cols
        counts = np.bincount(cols[keep], minlength=n)
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        pat.upper = (np.flatnonzero(keep), pat.indices[keep].copy(), indptr)
    return pat.upper


def factorize_spd(pat: SystemPattern, data: NDArray):
    """Sparse LDL^T of an SPD matrix in the pattern's layout; ``.solve(b)`` gives ``A^-1 b``.

    qdldl (no pivoting, AMD order) factorises only the upper triangle, about half the work of
    an LU, and its ordering and elimination tree are computed once per pattern: later calls
    (every Levenberg-Marquardt iteration) are numeric refactorisations only. The returned
    object is refactored in place by the next call on the same pattern. Raises RuntimeError
    when a pivot vanishes (the matrix is singular).
    """
    keep, rows, indptr = _upper_layout(pat)
    n = pat.size
    upper = sp.csc_matrix((data[keep], rows, indptr), shape=(n, n))
    try:
        if pat.ldl is None:
            pat.ldl = qdldl.Solver(upper, upper=True)
        else:
            pat.ldl.update(upper, upper=True)
    except (RuntimeError, ValueError) as exc:
        pat.ldl = None  # the factor's state is unknown after a failure: start afresh next time
        raise RuntimeError(str(exc)) from None
    return pat.ldl
