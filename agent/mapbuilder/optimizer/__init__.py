"""Pose-graph optimisation of submap poses: the graph, sparse pose adjustment, covariances.

    from agent.mapbuilder.optimizer import PoseGraph, SpaOptimizer, SpaOptions
    g = PoseGraph()
    g.add_node("a", (0, 0, 0)); g.add_node("b", (1, 0, 0))
    g.add_edge("a", "b", z=(1.0, 0.1, 0.0), information=np.eye(3))
    res = SpaOptimizer(SpaOptions()).optimize(g)   # writes the solution back into g

See docs/optimizer.md for conventions (residual = SE(2) logarithm, as gtsam's BetweenFactor).
"""

from agent.mapbuilder.optimizer.covariance import marginal_covariance, relative_covariance
from agent.mapbuilder.optimizer.graph import Edge, GraphError, PoseGraph
from agent.mapbuilder.optimizer.robust import Cauchy, Huber, RobustKernel
from agent.mapbuilder.optimizer.spa import OptimizeResult, SpaOptimizer, SpaOptions

__all__ = [
    "Cauchy",
    "Edge",
    "GraphError",
    "Huber",
    "OptimizeResult",
    "PoseGraph",
    "RobustKernel",
    "SpaOptimizer",
    "SpaOptions",
    "marginal_covariance",
    "relative_covariance",
]
