"""The global-map builder (paper section III-D-2): GPU fusion of all submaps by depth cost.

``MapBuilder(BuilderOptions()).render(submaps, poses, window=None) -> GlobalMap``; writers for
PNG, ROS map_server PGM + YAML and NPZ in :mod:`.outputs`. See ``docs/builder.md``.
"""

from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.map_builder import MapBuilder, RenderStats
from agent.mapbuilder.builder.options import BuilderOptions

__all__ = ["BuilderOptions", "GlobalMap", "MapBuilder", "RenderStats"]
