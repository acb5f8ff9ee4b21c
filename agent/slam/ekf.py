"""EKF on the robot's pose inside the current submap, and the motion models it predicts with.

The state is ``(x, y, theta)`` in the submap's frame; it starts at zero with zero covariance when
a submap opens (the paper's reset), grows with each odometry/gyro prediction and shrinks with each
registration. Its covariance at the moment the submap closes is the uncertainty of the odometry
constraint to the next submap.

Two motion models, switched by the IMU's tilt (paper section III-C): on level ground wheel
odometry is trusted for translation (and fused with the gyro for rotation); on ramps and rough
ground, where wheels slip, the odometry's translation noise is inflated so that registration
dominates, and the registration gate widens so the filter follows the matcher instead of
rejecting it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, wrap_angle
from agent.slam.options import EkfOptions


@dataclass(frozen=True, slots=True)
class MotionIncrement:
    """A motion ``delta`` in the robot frame at its start, and its covariance."""

    delta: NDArray[np.float64]
    covariance: NDArray[np.float64]


class MotionModel:
    """Turns an odometry increment (and, if present, the gyro's heading change) into a
    MotionIncrement with the noise of the model the tilt selects."""

    def __init__(self, options: EkfOptions | None = None) -> None:
        self.options = options or EkfOptions()

    def increment(
        self, odom_delta: NDArray[np.float64], gyro_dtheta: float | None, dt: float, slip: bool
    ) -> MotionIncrement:
        o = self.options
        dx, dy, dth = (float(v) for v in odom_delta)
        dist = float(np.hypot(dx, dy))
        trans_factor = o.slip_trans_factor if slip else 1.0
        sig_t = o.odom_trans_noise * dist * trans_factor + o.min_process_noise
        sig_odo = (o.odom_rot_noise * dist + o.odom_rot_per_rad * abs(dth)) * trans_factor
        sig_odo += o.min_process_noise
        theta, sig_th = dth, sig_odo
        if gyro_dtheta is not None and np.isfinite(gyro_dtheta):
            sig_g = o.gyro_noise * abs(gyro_dtheta) + o.gyro_noise_per_s * np.sqrt(max(dt, 0.0))
            sig_g += o.min_process_noise
            wo, wg = 1.0 / sig_odo**2, 1.0 / sig_g**2
            theta = (wo * dth + wg * gyro_dtheta) / (wo + wg)
            sig_th = float(np.sqrt(1.0 / (wo + wg)))
        cov = np.diag([sig_t**2, sig_t**2, sig_th**2])
        return MotionIncrement(np.array([dx, dy, theta]), cov)


class PoseEkf:
    """Pose and covariance in the submap frame; predict with motion, update with registration."""

    def __init__(self, options: EkfOptions | None = None) -> None:
        self.options = options or EkfOptions()
        self.x = np.zeros(3)
        self.P = np.zeros((3, 3))
        self.rejected = 0
        self._consecutive_rejects = 0

    def reset(self) -> None:
        """A new submap: the robot is at its origin, certainly."""
        self.x = np.zeros(3)
        self.P = np.zeros((3, 3))

    def predict(self, inc: MotionIncrement) -> None:
        dx, dy, _ = inc.delta
        c, s = np.cos(self.x[2]), np.sin(self.x[2])
        f = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
        g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.x = compose(self.x, inc.delta)
        self.P = f @ self.P @ f.T + g @ inc.covariance @ g.T

    def update_pose(
        self, z: NDArray[np.float64], r: NDArray[np.float64], slip: bool = False
    ) -> bool:
        """Fuse a direct pose measurement (registration); False if it failed the gate."""
        o = self.options
        y = np.asarray(z, dtype=np.float64) - self.x
        y[2] = wrap_angle(y[2])
        s = self.P + r
        try:
            s_inv = np.linalg.inv(s)
        except np.linalg.LinAlgError:
            return False
        chi2 = float(y @ s_inv @ y)
        gate = o.registration_gate * (o.slip_gate_factor if slip else 1.0)
        small = np.hypot(y[0], y[1]) < o.gate_floor_m and abs(y[2]) < o.gate_floor_rad
        # A filter that rejected several matches in a row has lost track: follow the matcher.
        lost = self._consecutive_rejects >= o.max_consecutive_rejects
        if chi2 > gate and not small and not lost:
            self.rejected += 1
            self._consecutive_rejects += 1
            return False
        self._consecutive_rejects = 0
        k = self.P @ s_inv
        ik = np.eye(3) - k
        self.x = self.x + k @ y
        self.x[2] = wrap_angle(self.x[2])
        self.P = ik @ self.P @ ik.T + k @ r @ k.T
        self.P = 0.5 * (self.P + self.P.T)
        return True
