"""Sparse pose adjustment: Levenberg-Marquardt on SE(2) over the free poses of a PoseGraph.

After Konolige et al., "Efficient Sparse Pose Adjustment for 2D Mapping" (IROS 2010): all
residuals and Jacobians are evaluated at once, the sparse normal equations are filled into a
cached CSC pattern in a fill-reducing order, and the damped system ``(H + lambda diag(H)) dx =
-g`` is solved by a sparse factorisation. A step that lowers the cost is kept and lambda
shrinks; one that does not is undone and lambda grows. The loop stops when an accepted step
lowers the cost by less than ``relative_tolerance`` of it (gtsam's rule), so a warm-started
incremental call after a small change ends after one or two iterations.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.geometry import wrap_angle
from agent.mapbuilder.optimizer.graph import PoseGraph
from agent.mapbuilder.optimizer.residuals import between_linearize, chi2, prior_linearize
from agent.mapbuilder.optimizer.robust import costs_and_weights
from agent.mapbuilder.optimizer.system import (
    SystemPattern,
    assemble_gradient,
    assemble_hessian,
    build_pattern,
    curvature,
    factorize_spd,
    weighted_jacobians,
)


@dataclass(frozen=True)
class SpaOptions:
    """Levenberg-Marquardt settings; the defaults serve every graph (no per-log tuning)."""

    max_iterations: int = 100
    relative_tolerance: float = 1e-5  # stop when an accepted step gains less than this fraction
    absolute_tolerance: float = 1e-9  # ... or less than this much cost
    # Marquardt damping relative to the Hessian diagonal. Nearly Gauss-Newton: on the nine 2D
    # benchmark graphs in the shared datasets 1e-9 needed the fewest factorisations, and
    # lambda grows by itself where a step fails.
    lambda_initial: float = 1e-9
    lambda_factor: float = 10.0
    lambda_min: float = 1e-12
    lambda_max: float = 1e8
    # After a full step, try one step with the previous factorisation (a "chord" step): it
    # costs a triangular solve instead of a factorisation and usually confirms convergence.
    reuse_factorization: bool = True
    # ... but only after a full step that turned the poses by less than this RMS angle
    # (radians) and removed less than this fraction of the cost: stale steps beyond these
    # bounds failed, within them succeeded (docs/choices.md)
    chord_max_rms_rotation: float = 0.01
    chord_max_relative_gain: float = 0.5


@dataclass
class OptimizeResult:
    cost_before: float
    cost_after: float
    iterations: int  # accepted linearisations (each may include rejected, re-damped solves)
    seconds: float
    converged: bool
    free_nodes: int = 0
    solves: int = 0  # factorisations, including rejected steps
    message: str = ""
    cost_history: list[float] = field(default_factory=list)


class _Objective:
    """Cost and linearisation restricted to the constraints that touch free nodes.

    Holds structure-of-arrays copies of those constraints (see ``residuals``), made once per
    graph structure.
    """

    def __init__(self, arrays: dict[str, NDArray], ea: NDArray, pa: NDArray) -> None:
        a = arrays
        self.ei, self.ej = a["ei"][ea], a["ej"][ea]
        self.ez = np.ascontiguousarray(a["ez"][ea].T)
        self.einfo = np.ascontiguousarray(a["einfo"][ea].transpose(1, 2, 0))
        self.rcode, self.rwidth = a["ercode"][ea], a["erwidth"][ea]
        self.robust = bool(self.rcode.any())
        self.pi = a["pi"][pa]
        self.pz = np.ascontiguousarray(a["pz"][pa].T)
        self.pinfo = np.ascontiguousarray(a["pinfo"][pa].transpose(1, 2, 0))

    def _edge_cost(self, ce: NDArray) -> tuple[float, NDArray | None]:
        if not self.robust:
            return 0.5 * float(ce.sum()), None
        rho, weight = costs_and_weights(ce, self.rcode, self.rwidth)
        return float(rho.sum()), weight

    def cost(self, xt: NDArray) -> float:
        """Cost of the active constraints at poses ``xt`` given as ``(3, n)`` rows."""
        re, _, _ = between_linearize(xt[:, self.ei], xt[:, self.ej], self.ez, jacobians=False)
        rp, _ = prior_linearize(xt[:, self.pi], self.pz, jacobians=False)
        return self._edge_cost(chi2(re, self.einfo))[0] + 0.5 * float(chi2(rp, self.pinfo).sum())

    def linearize(self, pat: SystemPattern, xt: NDArray) -> _Linearization:
        return _Linearization(self, pat, xt)


class _Linearization:
    """Residuals, Jacobians and gradient at one point; the Hessian is assembled on demand.

    A chord step needs only the gradient and one curvature ``dx^T H dx``, so when it confirms
    convergence the Hessian of the last point is never built.
    """

    def __init__(self, obj: _Objective, pat: SystemPattern, xt: NDArray) -> None:
        re, self.a_jac, self.b_jac = between_linearize(xt[:, obj.ei], xt[:, obj.ej], obj.ez)
        rp, self.p_jac = prior_linearize(xt[:, obj.pi], obj.pz)
        cost_e, weight = obj._edge_cost(chi2(re, obj.einfo))
        self.w_e = obj.einfo if weight is None else obj.einfo * weight
        self.w_p = obj.pinfo
        self.cost = cost_e + 0.5 * float(chi2(rp, obj.pinfo).sum())
        self.pat = pat
        self.wa, self.wb, self.wp = weighted_jacobians(self.w_e, self.a_jac, self.b_jac,
                                                       self.w_p, self.p_jac)
        self.g = assemble_gradient(pat, self.wa, self.wb, self.wp, re, rp)
        self._data: NDArray | None = None

    @property
    def hessian(self) -> NDArray:
        """CSC data of the Gauss-Newton Hessian in the pattern's layout."""
        if self._data is None:
            self._data = assemble_hessian(self.pat, self.a_jac, self.b_jac, self.p_jac,
                                          self.wa, self.wb, self.wp)
        return self._data

    def curvature(self, step: NDArray) -> float:
        return curvature(self.pat, self.a_jac, self.b_jac, self.p_jac, self.w_e, self.w_p, step)


def _chord_trustworthy(lin: _Linearization, step: NDArray, opt: SpaOptions) -> bool:
    """Whether a small gain from a stale-factor step really means convergence.

    The step ``dx = -F^-1 g`` used the previous factor F. If F agrees with the current Hessian
    H along dx (``dx^T H dx`` close to ``-g.dx = g^T F^-1 g``), then the Gauss-Newton model's
    best decrease ``0.5 g^T H^-1 g`` is close to ``-0.5 g.dx``, and that must be small too.
    """
    gdx = -float(lin.g @ step)
    if gdx <= 0:
        return False
    agreement = lin.curvature(step) / gdx
    predicted = 0.5 * gdx
    return 0.5 <= agreement <= 2.0 and predicted <= 2.0 * opt.relative_tolerance * lin.cost


class _ConstantChunk:
    """Constraints whose ends are all held: their cost, cached against their nodes' poses."""

    def __init__(self, obj: _Objective) -> None:
        self.obj = obj
        self.nodes = np.unique(np.concatenate([obj.ei, obj.ej]))
        self.poses: NDArray | None = None
        self.value = 0.0

    def cost(self, x: NDArray) -> float:
        if len(self.nodes) == 0:
            return 0.0
        current = x[:, self.nodes]
        if self.poses is None or not np.array_equal(current, self.poses):
            self.poses = current
            self.value = self.obj.cost(x)
        return self.value


class SpaOptimizer:
    """Optimises a PoseGraph in place. Keeps its sparsity pattern between calls on one graph."""

    def __init__(self, options: SpaOptions | None = None) -> None:
        self.options = options or SpaOptions()
        self._cache: tuple[weakref.ref, SystemPattern, _Objective] | None = None
        self._local: SpaOptimizer | None = None  # for optimize_local's neighbourhood copies
        # Constraints between held nodes, in chunks (one per growth step): cost only, cached.
        self._const: list[_ConstantChunk] = []

    def _prepare(self, graph: PoseGraph) -> tuple[SystemPattern, _Objective]:
        """The pattern for the graph's structure: cached, or rebuilt reusing the last order."""
        arrays = graph.arrays()
        previous = None
        if self._cache is not None and self._cache[0]() is graph:
            if self._cache[1].version == graph.structure_version:
                return self._cache[1], self._cache[2]
            previous = self._cache[1]
        # natural order: factorize_spd's qdldl orders the system itself (AMD)
        pat = build_pattern(arrays, graph.structure_version, previous, order=False)
        obj = _Objective(arrays, pat.e_act, pat.p_act)
        if pat.grown and previous is not None and len(self._const) < 16:
            # Held nodes kept their status: old constant edges stay constant; add the new ones
            # as a chunk (merged into one again after 16 chunks, so checks stay cheap).
            new = pat.e_const[pat.e_const >= previous.n_edges]
            if len(new):
                self._const.append(_ConstantChunk(_Objective(arrays, new, pat.p_act[:0])))
        else:
            self._const = [_ConstantChunk(_Objective(arrays, pat.e_const, pat.p_act[:0]))]
        self._cache = (weakref.ref(graph), pat, obj)
        return pat, obj

    def _constant_cost(self, x: NDArray) -> float:
        """Cost of the constraints between held nodes (most of the graph when most is fixed).

        It never changes during a solve, and each chunk is recomputed only when the poses of
        its nodes changed since the last call.
        """
        return sum(chunk.cost(x) for chunk in self._const)

    def optimize_local(self, graph: PoseGraph, keys, depth: int = 3) -> OptimizeResult:
        """Re-solve only the part of the graph within ``depth`` edges of ``keys``.

        The neighbourhood is copied with its boundary fixed (``PoseGraph.neighbourhood``),
        optimised, and its free poses written back; the rest of the graph does not move. Costs
        in the result are those of the neighbourhood. Use after a local change when a full
        solve is too slow; a full ``optimize`` remains the exact answer.
        """
        sub = self._local if self._local is not None else SpaOptimizer(self.options)
        self._local = sub
        part = graph.neighbourhood(keys, depth)
        res = sub.optimize(part)
        for key, pose in zip(part.keys(), part.pose_array(), strict=True):
            if not part.is_fixed(key):
                graph.set_pose(key, pose)
        return res

    def optimize(self, graph: PoseGraph) -> OptimizeResult:
        """Minimise the graph's cost over its free poses, starting from (and writing back) them."""
        t0 = time.perf_counter()
        opt = self.options
        pat, obj = self._prepare(graph)
        x = np.ascontiguousarray(graph.arrays()["poses"].T)  # (3, n) rows
        const = self._constant_cost(x)
        if pat.nf == 0:
            c = obj.cost(x) + const
            return OptimizeResult(c, c, 0, time.perf_counter() - t0, True, 0, 0,
                                  "no free nodes", [c])
        free = np.flatnonzero(pat.pos >= 0)
        # unknown k of the system is component (k % 3) of the node at block position k // 3
        block_node = np.empty(pat.nf, dtype=np.int64)
        block_node[pat.pos[free]] = free
        lin = obj.linearize(pat, x)
        cost = cost_before = lin.cost
        history = [cost + const]
        lam = opt.lambda_initial
        iterations = solves = 0
        converged = False
        message = "maximum iterations reached"
        diag = pat.diag_pos
        lu = None
        chord_ready = False
        if cost <= opt.absolute_tolerance:
            converged, message = True, "cost already at its minimum (zero)"
        while not converged and iterations < opt.max_iterations:
            chord = chord_ready and lu is not None
            chord_ready = False
            if not chord:
                data = lin.hessian
                d = data[diag]
                d_floor = np.maximum(d, 1e-9 * max(float(d.max()), 1e-300))
                damped = data.copy()
                damped[diag] = d + lam * d_floor
                try:
                    lu = factorize_spd(pat, damped)
                    solves += 1
                except RuntimeError:  # singular factor: damp harder
                    lu = None
            step = lu.solve(-lin.g) if lu is not None else None
            ok = step is not None and bool(np.isfinite(step).all())
            if ok:
                x_new = x.copy()
                x_new[:, block_node] += step.reshape(-1, 3).T
                x_new[2, block_node] = wrap_angle(x_new[2, block_node])
                new_cost = obj.cost(x_new)
            if ok and new_cost < cost:
                gain = cost - new_cost
                small = gain <= opt.relative_tolerance * cost or gain <= opt.absolute_tolerance
                if chord and small and not _chord_trustworthy(lin, step, opt):
                    # The stale factor may be why the gain is small: take a fresh step instead.
                    continue
                x = x_new
                iterations += 1
                history.append(new_cost + const)
                if not chord:
                    lam = max(lam / opt.lambda_factor, opt.lambda_min)
                if small:
                    cost = new_cost
                    converged = True
                    message = "relative cost decrease below tolerance"
                    break
                lin = obj.linearize(pat, x)
                cost = lin.cost
                # The Hessian depends on the poses through their rotations: after a step that
                # turned the poses little (RMS), in the nearly quadratic regime (the step did
                # not remove most of the cost), the old factor is still close to the new one.
                chord_ready = (
                    opt.reuse_factorization and not chord
                    and gain < opt.chord_max_relative_gain * (cost + gain)
                    and float(np.sqrt(np.mean(step[2::3] ** 2))) < opt.chord_max_rms_rotation
                )
            elif chord:
                continue  # the stale factor's step failed: take a fresh one from the same point
            else:
                if ok and new_cost - cost <= 1e-12 * max(cost, 1e-300):
                    converged = True  # no decrease possible at this precision: at a minimum
                    message = "cost cannot decrease further"
                    break
                lam *= opt.lambda_factor
                if lam > opt.lambda_max:
                    message = "lambda exceeded its maximum without a cost decrease"
                    converged = cost <= opt.absolute_tolerance
                    break
        graph._write_poses(x.T)
        return OptimizeResult(
            cost_before=cost_before + const, cost_after=cost + const, iterations=iterations,
            seconds=time.perf_counter() - t0, converged=converged, free_nodes=pat.nf,
            solves=solves, message=message, cost_history=history,
        )
