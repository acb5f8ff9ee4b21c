"""Operator (HMI) constraints: what a person at the GCS adds to the fleet's pose graph.

The paper's operators could tie two submaps together ("these are the same doorway") or pin a
submap to a surveyed position. Both become ordinary ``Constraint`` messages of kind
``operator`` under ``operator/constraints/<id>``: every agent stores and applies them like any
other constraint, and resync spreads them to agents that were away. Pure construction here; the
``magicmap operator`` command publishes them.
"""

from __future__ import annotations

import time

import numpy as np

from protocol import keys
from protocol.messages import Constraint
from protocol.submap import SubmapId

OPERATOR = "operator"
"""The sender and origin name operator input carries."""


def parse_submap(text: str) -> SubmapId:
    """``r1/12`` -> ``SubmapId("r1", 12)``, with a clear error for anything else."""
    robot, sep, seq = text.partition("/")
    if not sep or not seq.isdigit():
        raise ValueError(f"submap {text!r} must be written ROBOT/SEQ, e.g. r1/12")
    return SubmapId(keys.check_name(robot, "robot"), keys.check_seq(int(seq), "submap seq"))


def parse_triple(text: str, what: str) -> np.ndarray:
    """``x,y,theta`` (theta in degrees, as people type it) -> pose array in radians."""
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"{what} {text!r} must be three numbers x,y,theta_deg")
    try:
        x, y, t = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what} {text!r} must be three numbers x,y,theta_deg") from None
    if not all(np.isfinite([x, y, t])):
        raise ValueError(f"{what} {text!r} must be finite")
    return np.array([x, y, np.deg2rad(t)])


def information(sigma_xy_m: float, sigma_theta_deg: float) -> np.ndarray:
    if not (sigma_xy_m > 0 and sigma_theta_deg > 0):
        raise ValueError("standard deviations must be positive")
    s_t = np.deg2rad(sigma_theta_deg)
    return np.diag([1.0 / sigma_xy_m**2, 1.0 / sigma_xy_m**2, 1.0 / s_t**2])


def new_id(now: float | None = None) -> str:
    """A fresh operator constraint id (milliseconds since the epoch: unique per operator)."""
    return f"op-{int((time.time() if now is None else now) * 1000)}"


def relative_constraint(frm: SubmapId, to: SubmapId, z: np.ndarray, info: np.ndarray,
                        stamp: float, cid: str | None = None) -> Constraint:
    """``to``'s origin seen from ``frm``'s: ``z = inverse(x_frm) (+) x_to``."""
    return Constraint(id=cid or new_id(), kind="operator", frm=frm, to=to,
                      z=tuple(float(v) for v in z),
                      information=tuple(tuple(float(v) for v in row) for row in info),
                      stamp=stamp, origin=OPERATOR)


def fixed_pose_constraint(node: SubmapId, pose: np.ndarray, info: np.ndarray, stamp: float,
                          cid: str | None = None) -> Constraint:
    """A ground-truth pose of ``node`` in the fleet frame (a unary prior)."""
    return Constraint(id=cid or new_id(), kind="operator", frm=node, to=None,
                      z=tuple(float(v) for v in pose),
                      information=tuple(tuple(float(v) for v in row) for row in info),
                      stamp=stamp, origin=OPERATOR)
