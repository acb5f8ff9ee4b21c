"""Seeded wheel-odometry noise for logs that hold only corrected poses.

The motion between consecutive poses is split as in the odometry motion model of Thrun et al.
(Probabilistic Robotics, 2005, 5.4): a turn ``rot1`` towards the direction of travel, a straight
``trans`` and a turn ``rot2`` (a backward step turns towards its reverse and has a negative
``trans``). The split only places the motion; the noise follows what the wheels did, the
step's whole turn ``turn = rot1 + rot2`` and its travel:

    sigma_turn = a_rr |turn| + a_rt |trans|        sigma_trans = a_tt |trans| + a_tr |turn|

The turn's error turns the direction of travel by half of it (as on an arc). Thrun's model
gives ``rot1`` and ``rot2`` noise of their own, which an in-place turn of a pose point off the
axle (``rot1`` near 90 deg across a chord of a few cm) makes many times the turn's: that is
not what wheels do (docs/replay.md, "Odometry noise").
Then the systematic ``trans_scale`` / ``rot_scale`` (a wheel radius or wheel base that is not
the one the robot assumes) and, at ``hard``, a heading bias per metre travelled (a slow drift,
as a gyro-less robot's: its rate is ``bias_deg_per_m`` with a sign drawn per seed, plus a
random walk over distance). The noisy increments are chained from (0, 0, 0). Same ``seed`` and
level: the same odometry, bit for bit. The numbers and why: docs/replay.md, "Odometry noise".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.geometry import relative, wrap_angle


@dataclass(frozen=True)
class OdometryNoise:
    a_rr: float
    """rad of turn noise per rad turned."""
    a_rt: float
    """rad of turn noise per metre travelled."""
    a_tt: float
    """m of travel noise per metre travelled."""
    a_tr: float
    """m of travel noise per rad turned."""
    trans_scale: float = 1.0
    rot_scale: float = 1.0
    bias_deg_per_m: float = 0.0
    """Heading drift per metre travelled (sign drawn per seed)."""
    bias_walk_deg_per_m: float = 0.0
    """Random walk of that rate: its standard deviation after 100 m of travel (deg/m)."""


LEVELS: dict[str, OdometryNoise] = {
    "moderate": OdometryNoise(a_rr=0.05, a_rt=np.radians(0.5), a_tt=0.05, a_tr=0.01),
    "hard": OdometryNoise(a_rr=0.10, a_rt=np.radians(1.0), a_tt=0.10, a_tr=0.02,
                          trans_scale=0.97, rot_scale=1.02, bias_deg_per_m=0.3,
                          bias_walk_deg_per_m=0.1),
}


def noise_level(name: str) -> OdometryNoise:
    """The noise of a named level (``moderate`` or ``hard``); ValueError for another name."""
    try:
        return LEVELS[name]
    except KeyError:
        raise ValueError(f"unknown odometry noise level {name!r}; have: "
                         f"{', '.join(LEVELS)}") from None


def motion_parts(poses: NDArray) -> NDArray[np.float64]:
    """(N-1, 3) ``rot1, trans, rot2`` of the steps between consecutive poses (N, 3)."""
    d = relative(poses[:-1], poses[1:])
    dist = np.hypot(d[:, 0], d[:, 1])
    backwards = d[:, 0] < 0
    heading = np.where(dist > 1e-6, np.arctan2(d[:, 1], d[:, 0]), 0.0)
    rot1 = wrap_angle(np.where(backwards, heading + np.pi, heading))
    trans = np.where(backwards, -dist, dist)
    rot2 = wrap_angle(d[:, 2] - rot1)
    return np.column_stack([rot1, trans, rot2])


def chain(parts: NDArray) -> NDArray[np.float64]:
    """Poses (N+1, 3) from (0, 0, 0) through the ``rot1, trans, rot2`` steps (N, 3)."""
    rot1, trans, rot2 = parts.T
    heading_before = np.concatenate([[0.0], np.cumsum(rot1 + rot2)[:-1]])
    direction = heading_before + rot1
    xy = np.cumsum(np.column_stack([trans * np.cos(direction), trans * np.sin(direction)]),
                   axis=0)
    theta = wrap_angle(np.cumsum(rot1 + rot2))
    return np.vstack([np.zeros(3), np.column_stack([xy, theta])])


def noisy_odometry(poses: NDArray, noise: OdometryNoise | str, seed: int
                   ) -> NDArray[np.float64]:
    """Odometry poses (N, 3), from (0, 0, 0), for a robot whose true poses are ``poses``
    (N, 3), corrupted by ``noise`` (a level name or an :class:`OdometryNoise`) with ``seed``."""
    n = noise_level(noise) if isinstance(noise, str) else noise
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if len(poses) < 2:
        return np.zeros((len(poses), 3))
    parts = motion_parts(poses)
    rng = np.random.default_rng(seed)
    rot1, trans, rot2 = parts.T
    at = np.abs(trans)
    turn = wrap_angle(rot1 + rot2)
    s_turn = n.a_rr * np.abs(turn) + n.a_rt * at
    s_trans = n.a_tt * at + n.a_tr * np.abs(turn)
    eps = rng.standard_normal((len(parts), 2))
    turn_error = (turn + s_turn * eps[:, 0]) * n.rot_scale - turn
    rot1 = rot1 + 0.5 * turn_error
    rot2 = turn + turn_error - rot1
    trans = (trans + s_trans * eps[:, 1]) * n.trans_scale
    if n.bias_deg_per_m or n.bias_walk_deg_per_m:
        sign = 1.0 if rng.random() < 0.5 else -1.0
        # the rate's random walk over distance: variance grows as travelled / 100 m
        walk = np.cumsum(rng.standard_normal(len(parts)) * np.sqrt(at / 100.0))
        rate = np.radians(sign * n.bias_deg_per_m + n.bias_walk_deg_per_m * walk)
        rot2 = rot2 + rate * at
    return chain(np.column_stack([rot1, trans, rot2]))
