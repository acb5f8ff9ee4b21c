"""Readers for recorded sensor logs: CARMEN laser logs and splitting one log into robots.

Pose-graph files (g2o, TORO, iSAM) live in ``agent.io.posegraph_files``.
"""
