"""``SubmapMatcher``: the relative pose of a source submap in a target's frame, with covariance.

Three stages, each an exhaustive or branch-and-bound search over one correlation problem:

1. coarse: the full window (paper: +-5 m, +-30 deg in 9 steps) on a wide likelihood, centred on
   the prior's mean; exhaustive on the GPU (returning the whole surface, figure 4) or branch and
   bound on the CPU, both maximising ``score / T + log prior``;
2. refine: fine angles and half-cell shifts around the coarse best on a narrow likelihood; the
   posterior's mean and covariance there give the constraint;
3. survey: translations of +-``survey_half_m`` at the refined angle; its translation covariance
   shows corridors (long ridges) and its eigenvalue ratio scales the score.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from agent.mapbuilder.matcher.branch_bound import (
    BranchAndBound,
    SearchResult,
    exhaustive_best,
    objective_surface,
)
from agent.mapbuilder.matcher.exhaustive import correlate, gpu_correlator
from agent.mapbuilder.matcher.gaussian import PosePrior
from agent.mapbuilder.matcher.likelihood import (
    LikelihoodGrid,
    build_likelihood,
    obstacle_distance,
    source_points,
)
from agent.mapbuilder.matcher.options import MatcherOptions, SearchWindow
from agent.mapbuilder.matcher.posterior import (
    eigen_ratio,
    floor_covariance,
    posterior_stats,
)
from agent.mapbuilder.matcher.problem import CorrelationProblem, build_problem
from protocol.submap import Submap, SubmapId


@dataclass(frozen=True)
class Peak:
    """A local maximum of the coarse surface: pose (source in target frame) and mean score."""

    pose: NDArray[np.float64]
    score: float


@dataclass
class MatchResult:
    """One match attempt.

    ``pose`` = posterior mean of ``relative(x_target, x_source)``; ``information`` = inverse of
    ``covariance``; ``score`` = best mean likelihood times ``eigen_ratio`` (corridor penalty);
    ``proposed`` says whether it passed ``min_score`` and the ambiguity test (it still needs
    validation), and ``reason`` why not; ``runner_up_nats`` is the log posterior of the best
    distinct second mode of the translation survey relative to the best (0 = equally likely).
    ``surface`` is the coarse score surface ``(T, ny, nx)`` when the
    exhaustive search ran (``surface_poses`` gives each cell's pose).
    """

    source: SubmapId
    target: SubmapId
    pose: NDArray[np.float64]
    covariance: NDArray[np.float64]
    information: NDArray[np.float64]
    score: float
    raw_score: float
    eigen_ratio: float
    runner_up_nats: float
    points: int
    method: str
    lookups: int
    seconds: float
    prior: PosePrior
    proposed: bool
    reason: str = ""
    peaks: list[Peak] = field(default_factory=list)
    surface: NDArray[np.float32] | None = None
    coarse_problem: CorrelationProblem | None = None

    def surface_poses(self) -> NDArray[np.float64] | None:
        return None if self.coarse_problem is None else self.coarse_problem.poses()


def _as_prior(prior: PosePrior | ArrayLike | None) -> PosePrior:
    if prior is None:
        return PosePrior(np.zeros(3))
    if isinstance(prior, PosePrior):
        return prior
    return PosePrior(np.asarray(prior, dtype=np.float64), source="guess")


class SubmapMatcher:
    """Matches submap pairs; holds a small cache of target likelihoods (reused across sources):
    the grids of at most ``cache_size`` targets, and the distance maps of the last
    ``DISTANCE_MAPS`` targets only.

    A distance map takes 8 bytes a cell where a grid takes one, and it is needed again only
    for a target's second sigma, which the refinement asks for right after the coarse search:
    a GCS meets most targets only a few times in a mission, so holding more targets' grids
    saves more than holding their distance maps would (docs/matcher.md, "Likelihood
    cache")."""

    DISTANCE_MAPS = 4

    def __init__(self, options: MatcherOptions | None = None, cache_size: int = 32) -> None:
        self.options = options or MatcherOptions()
        self._cache: OrderedDict[tuple, dict[float, LikelihoodGrid]] = OrderedDict()
        self._distances: OrderedDict[tuple, NDArray[np.float64] | None] = OrderedDict()
        self._cache_size = cache_size

    # -- pieces -------------------------------------------------------------------------------
    def likelihood(self, target: Submap, sigma_m: float) -> LikelihoodGrid:
        key = (target.id, target.revision, target.shape)
        grids = self._cache.get(key)
        if grids is None:
            grids = self._cache[key] = {}
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        grid = grids.get(sigma_m)
        if grid is None:
            if key in self._distances:
                self._distances.move_to_end(key)
            else:
                self._distances[key] = obstacle_distance(target, self.options.occupied_threshold)
                while len(self._distances) > self.DISTANCE_MAPS:
                    self._distances.popitem(last=False)
            grid = grids[sigma_m] = build_likelihood(target, sigma_m,
                                                     self.options.occupied_threshold,
                                                     self._distances[key])
        return grid

    def coarse_problem(self, points: NDArray[np.float64], target: Submap,
                       center: NDArray[np.float64], window: SearchWindow | None = None
                       ) -> CorrelationProblem:
        o = self.options
        w = window or o.window
        th = center[2] + np.array(w.angle_offsets())
        tr = np.stack([np.zeros_like(th), np.zeros_like(th), th], axis=-1)
        hx, hy = w.half_cells(target.resolution)
        return build_problem(points, self.likelihood(target, o.blur_sigma_m), center[:2], tr,
                             hx, hy)

    def refine_problem(self, points: NDArray[np.float64], target: Submap,
                       center: NDArray[np.float64], half_theta_deg: float, half_cells: int,
                       subcell: bool) -> CorrelationProblem:
        """Fine angles (times half-cell shifts when ``subcell``) around ``center``."""
        o = self.options
        n = int(round(half_theta_deg / o.refine_angle_step_deg))
        th = center[2] + np.radians(o.refine_angle_step_deg) * np.arange(-n, n + 1)
        shifts = (0.0, 0.5 * target.resolution) if subcell else (0.0,)
        tr = np.array([[sx, sy, a] for a in th for sx in shifts for sy in shifts])
        return build_problem(points, self.likelihood(target, o.refine_sigma_m), center[:2], tr,
                             half_cells, half_cells)

    def _search(self, problem: CorrelationProblem, prior: PosePrior, exhaustive: bool
                ) -> tuple[SearchResult, NDArray[np.uint32] | None]:
        t = self.options.score_temperature
        if exhaustive:
            sums = correlate(problem, self.options.use_gpu)
            return exhaustive_best(problem, sums, prior, t), sums
        return BranchAndBound(problem).search(prior, t), None

    def _use_exhaustive(self) -> bool:
        """``auto``: the exhaustive kernel on a real GPU; on a CPU rasteriser (lavapipe) or with
        no adapter, branch and bound, which finds the same optimum with a small fraction of the
        work (docs/choices.md)."""
        m = self.options.method
        if m == "auto":
            corr = gpu_correlator() if self.options.use_gpu else None
            return corr is not None and not corr.ctx.is_cpu
        return m == "exhaustive"

    # -- the match ----------------------------------------------------------------------------
    def match(self, source: Submap, target: Submap,
              prior: PosePrior | ArrayLike | None = None,
              window: SearchWindow | None = None) -> MatchResult:
        """Match ``source`` against ``target``; ``prior`` is a :class:`PosePrior`, an initial
        guess ``(3,)`` of ``relative(x_target, x_source)``, or ``None`` (identity guess);
        ``window`` replaces the options' coarse window for this search."""
        if abs(source.resolution - target.resolution) > 1e-9:
            raise ValueError(f"cannot match {source.id} ({source.resolution} m cells) against "
                             f"{target.id} ({target.resolution} m cells)")
        o = self.options
        start = time.perf_counter()
        pr = _as_prior(prior)
        points = source_points(source, o.occupied_threshold, o.max_points)
        exhaustive = self._use_exhaustive()
        method = ("exhaustive-gpu" if exhaustive and o.use_gpu and gpu_correlator() is not None
                  else "exhaustive-numpy" if exhaustive else "branch_bound")
        if len(points) < o.min_points:
            eye = np.eye(3)
            return MatchResult(source.id, target.id, pr.mean.copy(), eye * 1e6, eye * 1e-6, 0.0,
                               0.0, 0.0, -np.inf, len(points), method, 0,
                               time.perf_counter() - start, pr, False,
                               f"too_few_points ({len(points)} < {o.min_points})")

        coarse = self.coarse_problem(points, target, pr.mean, window)
        best, sums = self._search(coarse, pr, exhaustive)
        lookups = best.lookups
        coarse_pose = coarse.pose_of(best.t, best.j, best.i)

        refine = self.refine_problem(points, target, coarse_pose, o.refine_half_theta_deg,
                                     o.refine_half_cells, subcell=False)
        # a few thousand hypotheses: the exhaustive reference is quicker than pruning them
        fine_best = exhaustive_best(refine, correlate(refine, use_gpu=False), pr,
                                    o.score_temperature)
        lookups += fine_best.lookups
        fine = self.refine_problem(points, target, refine.pose_of(fine_best.t, fine_best.j,
                                                                  fine_best.i),
                                   o.posterior_half_theta_deg, o.posterior_half_cells,
                                   subcell=True)
        # small surfaces: the NumPy reference beats a device round trip on them
        fine_sums = correlate(fine, use_gpu=False)
        lookups += fine.hypotheses * int(fine.offsets[-1])
        log_post = objective_surface(fine, fine_sums, pr, o.score_temperature)
        stats = posterior_stats(fine.poses(), log_post)
        raw_score = float(fine_sums.max()) * fine.score_scale()

        # survey translations at the refined angle for the shape of the basin
        k = int(round(o.survey_half_m / target.resolution))
        tr = np.array([[0.0, 0.0, stats.mean[2]]])
        survey = build_problem(points, self.likelihood(target, o.refine_sigma_m),
                               stats.mode[:2], tr, k, k)
        survey_sums = correlate(survey, use_gpu=False)
        lookups += survey.hypotheses * int(survey.offsets[-1])
        survey_post = objective_surface(survey, survey_sums, pr, o.score_temperature)
        survey_stats = posterior_stats(survey.poses(), survey_post)
        runner_up = _runner_up(survey, survey_post, o.ambiguity_radius_m)

        # widen the translation block to the survey's where that is wider (a corridor's ridge
        # reaches beyond the refine window); adding a PSD difference keeps the matrix PSD
        cov = stats.covariance.copy()
        ev, vec = np.linalg.eigh(survey_stats.covariance[:2, :2] - cov[:2, :2])
        cov[:2, :2] += (vec * np.maximum(ev, 0.0)) @ vec.T
        cov = floor_covariance(cov, o.covariance_floor_m, np.radians(o.covariance_floor_deg))
        ratio = eigen_ratio(cov[:2, :2])
        score = raw_score * ratio
        if score < o.min_score:
            reason = f"low_score ({score:.3f} < {o.min_score})"
        elif runner_up > -o.ambiguity_nats:
            reason = f"ambiguous (a second mode {runner_up:.2f} nats below the best)"
        else:
            reason = ""
        proposed = not reason

        peaks: list[Peak] = []
        surface = None
        if sums is not None:
            surface = (sums.astype(np.float32) * np.float32(coarse.score_scale()))
            peaks = _peaks(coarse, surface)
        else:
            peaks = [Peak(coarse_pose, best.score)]
        return MatchResult(
            source=source.id, target=target.id, pose=stats.mean, covariance=cov,
            information=np.linalg.inv(cov), score=float(score), raw_score=raw_score,
            eigen_ratio=ratio, runner_up_nats=float(runner_up), points=len(points),
            method=method, lookups=int(lookups),
            seconds=time.perf_counter() - start, prior=pr, proposed=bool(proposed),
            reason=reason, peaks=peaks, surface=surface,
            coarse_problem=coarse if sums is not None else None)


def _runner_up(problem: CorrelationProblem, log_post: NDArray[np.float64], radius_m: float
               ) -> float:
    """Log posterior of the best local maximum farther than ``radius_m`` from the best cell,
    relative to the best (<= 0; ``-inf`` if there is none): a distinct second mode close to 0
    means the scene repeats itself and either mode could be the truth."""
    lp = log_post[0]
    best = np.unravel_index(int(np.argmax(lp)), lp.shape)
    local = ndimage.maximum_filter(lp, size=3, mode="nearest")
    jj, ii = np.nonzero((lp == local) & np.isfinite(lp))
    far = np.hypot(jj - best[0], ii - best[1]) * problem.resolution > radius_m
    if not far.any():
        return -np.inf
    return float(lp[jj[far], ii[far]].max() - lp[best])


def _peaks(problem: CorrelationProblem, surface: NDArray[np.float32], count: int = 5
           ) -> list[Peak]:
    """The ``count`` highest local maxima of the surface (the "best cells" of figure 4)."""
    local = ndimage.maximum_filter(surface, size=(3, 5, 5), mode="nearest")
    cand = np.flatnonzero((surface == local) & (surface > 0))
    if cand.size == 0:
        return []
    top = cand[np.argsort(-surface.reshape(-1)[cand])[:count]]
    out = []
    for flat in top:
        t, j, i = np.unravel_index(int(flat), surface.shape)
        out.append(Peak(problem.pose_of(t, j, i), float(surface[t, j, i])))
    return out
