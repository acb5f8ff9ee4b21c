"""Submap matcher (paper section III-D-3): exhaustive correlation, priors, posterior, validation.

Pure computation: arrays in, arrays out; no Zenoh, no asyncio. See ``docs/matcher.md``.

    from agent.mapbuilder.matcher import SubmapMatcher, MatcherOptions, relative_pose_prior
    prior = relative_pose_prior(graph, target.id, source.id)
    result = SubmapMatcher(MatcherOptions()).match(source, target, prior)
"""

from agent.mapbuilder.matcher.branch_bound import BranchAndBound, SearchResult
from agent.mapbuilder.matcher.candidates import CandidateOptions, CandidateSelector, Footprint
from agent.mapbuilder.matcher.cycle import CycleReport, MatchConstraint, MatchingCycle
from agent.mapbuilder.matcher.exhaustive import correlate, correlate_numpy, gpu_correlator
from agent.mapbuilder.matcher.gaussian import PosePrior
from agent.mapbuilder.matcher.likelihood import LikelihoodGrid, build_likelihood
from agent.mapbuilder.matcher.matcher import MatchResult, Peak, SubmapMatcher
from agent.mapbuilder.matcher.options import MatcherOptions, SearchWindow
from agent.mapbuilder.matcher.prior import PriorOptions, relative_pose_prior
from agent.mapbuilder.matcher.problem import CorrelationProblem, build_problem
from agent.mapbuilder.matcher.validation import (
    MatchValidator,
    RejectionCounts,
    ValidationOptions,
    ValidationResult,
)

__all__ = [
    "BranchAndBound",
    "CandidateOptions",
    "CandidateSelector",
    "CorrelationProblem",
    "CycleReport",
    "Footprint",
    "LikelihoodGrid",
    "MatchConstraint",
    "MatchResult",
    "MatchValidator",
    "MatcherOptions",
    "MatchingCycle",
    "Peak",
    "PosePrior",
    "PriorOptions",
    "RejectionCounts",
    "SearchResult",
    "SearchWindow",
    "SubmapMatcher",
    "ValidationOptions",
    "ValidationResult",
    "build_likelihood",
    "build_problem",
    "correlate",
    "correlate_numpy",
    "gpu_correlator",
    "relative_pose_prior",
]
