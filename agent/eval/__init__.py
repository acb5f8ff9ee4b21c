"""Accuracy metrics against ground truth: relations (Kümmerle et al. 2009), absolute trajectory
error against simulated truth, and map quality against the ground-truth raster."""

from agent.eval.map_quality import FeatureErrors, MapQuality, feature_errors, map_quality
from agent.eval.relations import Relations, RelationsResult, read_relations, relations_error
from agent.eval.trajectory import AteResult, absolute_trajectory_error, align_se2, fleet_ate

__all__ = ["AteResult", "FeatureErrors", "MapQuality", "Relations", "RelationsResult",
           "absolute_trajectory_error", "align_se2", "feature_errors", "fleet_ate",
           "map_quality", "read_relations", "relations_error"]
