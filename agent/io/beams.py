"""Beam geometry of CARMEN laser messages that carry no angles of their own (FLASER, RLASER).

A FLASER line gives only the number of readings; the scanner is a SICK-type 180 deg unit. Two
conventions occur, and the count tells them apart: an odd count (181, 361) has a beam at both
ends of the half-circle (N - 1 steps of 180 / (N - 1) deg), an even count (180, 360) has N
steps of 180 / N deg from -90 deg (the last beam one step short of +90 deg). The public logs
agree (docs/replay.md, "Beam geometry": consecutive keyframe scans of the corrected logs overlay
best under this rule).
"""

from __future__ import annotations

import math

FIELD_OF_VIEW = math.pi
"""FLASER/RLASER scanners cover a half-circle about the laser's heading."""


def flaser_geometry(n: int) -> tuple[float, float]:
    """``(angle_min, angle_increment)`` in radians of an ``n``-beam FLASER scan; beam ``k``
    points at ``angle_min + k * angle_increment`` in the laser frame. Raises ValueError for
    ``n < 2``."""
    if n < 2:
        raise ValueError(f"flaser_geometry: need at least 2 beams, got {n}")
    steps = n - 1 if n % 2 else n
    return -FIELD_OF_VIEW / 2, FIELD_OF_VIEW / steps
