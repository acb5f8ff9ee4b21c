"""Exact accelerated search: multi-resolution branch and bound over a correlation problem.

In the manner of Cartographer's fast correlative scan matcher: for level ``k`` a grid holds the
maximum of the likelihood over each ``2^k x 2^k`` block of cells, so a node covering
``2^k x 2^k`` translations at one angle has an upper bound = the sum of those maxima under its
points (plus an upper bound of the prior's log density over the node's box). Nodes whose bound
is below the best exact value found so far cannot hold the optimum and are dropped.

Unlike Cartographer's depth-first recursion, each level is processed as one vectorised batch
(a Python loop over levels, never over nodes or points); a greedy dive from the best node of a
level keeps the lower bound tight. The result is the same hypothesis as the exhaustive argmax of
``score / temperature + log prior`` (up to exact ties).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.matcher.gaussian import PosePrior
from agent.mapbuilder.matcher.problem import CorrelationProblem

_NODE_CHUNK = 4096


@dataclass(frozen=True)
class SearchResult:
    """The best hypothesis ``(t, j, i)`` of a problem, its objective and the work it took.

    ``lookups`` counts likelihood reads (node x point); the exhaustive search needs
    ``problem.hypotheses * points``.
    """

    t: int
    j: int
    i: int
    value: float
    score: float
    lookups: int


def objective_surface(problem: CorrelationProblem, sums: NDArray[np.uint32],
                      prior: PosePrior | None, temperature: float) -> NDArray[np.float64]:
    """``score / temperature + log prior`` for every hypothesis of an integer surface."""
    value = sums.astype(np.float64) * (problem.score_scale() / temperature)
    if prior is not None and not prior.flat:
        value = value + prior.log_density(problem.poses())
    return value


def exhaustive_best(problem: CorrelationProblem, sums: NDArray[np.uint32],
                    prior: PosePrior | None, temperature: float) -> SearchResult:
    value = objective_surface(problem, sums, prior, temperature)
    t, j, i = np.unravel_index(int(np.argmax(value)), value.shape)
    n = int(problem.offsets[-1])
    return SearchResult(int(t), int(j), int(i), float(value[t, j, i]),
                        float(sums[t, j, i]) * problem.score_scale(), problem.hypotheses * n)


class BranchAndBound:
    """Branch and bound over one :class:`CorrelationProblem` (pooled grids built once)."""

    def __init__(self, problem: CorrelationProblem, max_level: int = 6) -> None:
        self.problem = problem
        t_count, ny, nx = problem.shape
        self.top = int(min(max_level, max(0, np.ceil(np.log2(max(nx, ny))))))
        grid = problem.padded  # uint8: maxima of uint8 stay uint8, a quarter of the traffic
        self.width = grid.shape[1]
        self.levels = [grid.reshape(-1)]
        for k in range(1, self.top + 1):
            s = 1 << (k - 1)
            g = grid.copy()
            g[:, :-s] = np.maximum(g[:, :-s], grid[:, s:])
            g2 = g.copy()
            g2[:-s, :] = np.maximum(g[:-s, :], g[s:, :])
            grid = g2
            self.levels.append(grid.reshape(-1))
        # every transform's points as flat indices, padded to one length with cell (0, 0): the
        # window's offsets from there stay inside the zero padding, so leaves read exact zeros
        # (coarse levels may read a little data there, which only loosens their bounds)
        counts = np.diff(problem.offsets)
        self.n_max = int(max(counts.max(initial=0), 1))
        base = np.zeros((t_count, self.n_max), dtype=np.int64)
        flat = problem.rows_flat.astype(np.int64) * self.width + problem.cols_flat
        for t in range(t_count):  # a handful of transforms
            a, b = problem.offsets[t], problem.offsets[t + 1]
            base[t, :b - a] = flat[a:b]
        self.base = base

    def _sums(self, level: int, t: NDArray, j: NDArray, i: NDArray) -> NDArray[np.int64]:
        grid = self.levels[level]
        out = np.empty(len(t), dtype=np.int64)
        for a in range(0, len(t), _NODE_CHUNK):
            sl = slice(a, a + _NODE_CHUNK)
            idx = self.base[t[sl]] + (j[sl] * self.width + i[sl])[:, None]
            out[sl] = grid[idx].sum(axis=1)
        return out

    def _values(self, level: int, t: NDArray, j: NDArray, i: NDArray,
                prior: PosePrior | None, temperature: float) -> NDArray[np.float64]:
        p = self.problem
        v = self._sums(level, t, j, i).astype(np.float64) * (p.score_scale() / temperature)
        if prior is None or prior.flat:
            return v
        _, ny, nx = p.shape
        tr = p.transforms[t]
        x0 = p.center[0] + tr[:, 0] + (i - p.half_x) * p.resolution
        y0 = p.center[1] + tr[:, 1] + (j - p.half_y) * p.resolution
        if level == 0:
            poses = np.stack([x0, y0, tr[:, 2]], axis=-1)
            return v + prior.log_density(poses)
        span = (1 << level) - 1
        x1 = p.center[0] + tr[:, 0] + (np.minimum(i + span, nx - 1) - p.half_x) * p.resolution
        y1 = p.center[1] + tr[:, 1] + (np.minimum(j + span, ny - 1) - p.half_y) * p.resolution
        return v + prior.max_log_over_box(x0, x1, y0, y1, tr[:, 2])

    def _children(self, level: int, t: NDArray, j: NDArray, i: NDArray
                  ) -> tuple[NDArray, NDArray, NDArray]:
        _, ny, nx = self.problem.shape
        s = 1 << (level - 1)
        ct = np.repeat(t, 4)
        cj = (j[:, None] + np.array([0, 0, s, s])).ravel()
        ci = (i[:, None] + np.array([0, s, 0, s])).ravel()
        ok = (cj < ny) & (ci < nx)
        return ct[ok], cj[ok], ci[ok]

    def _dive(self, level: int, t: int, j: int, i: int, prior: PosePrior | None,
              temperature: float) -> tuple[float, tuple[int, int, int], int]:
        """Greedy descent to a leaf: a feasible hypothesis, hence a lower bound."""
        node = (np.array([t]), np.array([j]), np.array([i]))
        work = 0
        for k in range(level, 0, -1):
            ct, cj, ci = self._children(k, *node)
            v = self._values(k - 1, ct, cj, ci, prior, temperature)
            work += len(ct) * self.n_max
            b = int(np.argmax(v))
            node = (ct[b:b + 1], cj[b:b + 1], ci[b:b + 1])
        leaf_v = self._values(0, *node, prior, temperature)[0]
        return float(leaf_v), (int(node[0][0]), int(node[1][0]), int(node[2][0])), work

    def search(self, prior: PosePrior | None, temperature: float) -> SearchResult:
        p = self.problem
        t_count, ny, nx = p.shape
        s = 1 << self.top
        tt, jj, ii = np.meshgrid(np.arange(t_count), np.arange(0, ny, s), np.arange(0, nx, s),
                                 indexing="ij")
        t, j, i = tt.ravel(), jj.ravel(), ii.ravel()
        lower, best, work = -np.inf, (0, 0, 0), 0
        for level in range(self.top, -1, -1):
            ub = self._values(level, t, j, i, prior, temperature)
            work += len(t) * self.n_max
            if level == 0:
                b = int(np.argmax(ub))
                if ub[b] >= lower:
                    lower, best = float(ub[b]), (int(t[b]), int(j[b]), int(i[b]))
                break
            b = int(np.argmax(ub))
            if ub[b] > lower:  # dive from the most promising node to tighten the bound
                v, leaf, w = self._dive(level, int(t[b]), int(j[b]), int(i[b]), prior,
                                        temperature)
                work += w
                if v > lower:
                    lower, best = v, leaf
            keep = ub >= lower - 1e-9
            t, j, i = self._children(level, t[keep], j[keep], i[keep])
        bt, bj, bi = best
        score = float(self._sums(0, np.array([bt]), np.array([bj]), np.array([bi]))[0])
        return SearchResult(bt, bj, bi, lower, score * p.score_scale(), int(work))
