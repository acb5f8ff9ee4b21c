"""Submap matcher (paper section III-D-3): exhaustive correlation, priors, posterior, validation.

Pure computation: arrays in, arrays out; no Zenoh, no asyncio. See ``docs/matcher.md``.
"""

from agent.mapbuilder.matcher.exhaustive import correlate, correlate_numpy, gpu_correlator
from agent.mapbuilder.matcher.likelihood import LikelihoodGrid, build_likelihood
from agent.mapbuilder.matcher.options import MatcherOptions, SearchWindow
from agent.mapbuilder.matcher.problem import CorrelationProblem, build_problem

__all__ = [
    "CorrelationProblem",
    "LikelihoodGrid",
    "MatcherOptions",
    "SearchWindow",
    "build_likelihood",
    "build_problem",
    "correlate",
    "correlate_numpy",
    "gpu_correlator",
]
