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
import struct
from fractions import Fraction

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


MAX_PI_DENOMINATOR = 4096
"""Largest denominator ``q`` of the ``pi * p / q`` angles :func:`exact_angle` restores: every
scanner geometry in use is such a fraction (half-circles in 180, 181, 360 or 361 beams, 0.25
deg = pi / 720, Hokuyo's 1024 steps per turn = pi / 512, 270 deg fields of view = 3 pi / 4)."""


def exact_angle(value: float) -> float:
    """The float64 angle that a float32 field (``sensor_msgs/LaserScan``'s ``angle_min``,
    ``angle_increment``) rounded, where it is a fraction ``pi * p / q`` (``q`` at most
    ``MAX_PI_DENOMINATOR``) whose float32 rounding is ``value``; otherwise ``value`` itself.

    The change is below one float32 step (6e-8 of the angle), so it never moves a beam
    measurably; what it restores is bit-for-bit agreement with the float64 geometry the scan
    was recorded with (a CARMEN log converted to a bag replays as the log does)."""
    v = float(value)
    if not math.isfinite(v) or v == 0.0 or abs(v) > 4 * math.pi:
        return v
    as_float32 = struct.pack("<f", v)
    if struct.unpack("<f", as_float32)[0] != v:
        return v  # not a float32 value: nothing was rounded
    ratio = Fraction(v / math.pi).limit_denominator(MAX_PI_DENOMINATOR)
    candidate = math.pi * ratio.numerator / ratio.denominator
    return candidate if struct.pack("<f", candidate) == as_float32 else v
