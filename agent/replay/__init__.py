"""Offline replay of recorded logs through the whole mapping pipeline (issue 9).

``ReplayPipeline(profile).run(streams)`` streams each robot's readings through its own
``LocalSlam``, keeps the pose graph of submaps, closes loops with the submap matcher (same
robot and across robots), optimises, and returns a per-scan trajectory. See ``docs/replay.md``.
"""

from agent.replay.pipeline import ReplayPipeline, ReplayResult, RobotStream
from agent.replay.profile import PROFILES, ReplayProfile, load_profile

__all__ = ["PROFILES", "ReplayPipeline", "ReplayProfile", "ReplayResult", "RobotStream",
           "load_profile"]
