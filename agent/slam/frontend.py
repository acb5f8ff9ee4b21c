"""LocalSlam: the per-robot front-end that turns sensor readings into submaps and constraints.

One instance per robot, fed every reading in stamp order with ``add``; each call returns the
events it produced. Pure computation: no clock, no I/O, no Zenoh, so the same object serves the
simulator, CARMEN log replay and a live robot.

Per laser scan: predict with odometry (and the gyro), register the scan against the submap's
reference cloud, fuse the match in the EKF, integrate the scan into the 10 cm grid at the fused
pose, and close the submap after ``close_distance`` metres of travel. On closing, the EKF's pose
and covariance become the odometry constraint to the next submap, whose local pose starts at zero
with zero uncertainty. GPS fixes that pass the quality and innovation gates become a prior on the
current submap's origin (at most one per submap).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.geometry import compose, inverse, relative, transform_points
from agent.sensors import (
    Compass,
    GpsFix,
    Imu,
    KnownMovers,
    LaserScan,
    Odometry,
    SensorReading,
    TerrainProfile,
)
from agent.slam.ekf import MotionModel, PoseEkf
from agent.slam.events import Event, GpsPrior, OdometryConstraint, SubmapClosed, SubmapUpdated
from agent.slam.gps_filter import GpsFilter, origin_prior
from agent.slam.grid import LogOddsGrid, vertical_cost
from agent.slam.options import LocalSlamOptions
from agent.slam.registration import ReferenceCloud, ScanRegistration, scan_normals
from protocol.submap import Submap, SubmapId

_READING_TYPES = (LaserScan, Odometry, Imu, GpsFix, Compass, TerrainProfile, KnownMovers)


@dataclass(slots=True)
class FrontendStats:
    """Counters a benchmark or a log line can show."""

    scans: int = 0
    registered: int = 0
    registration_failed: int = 0
    registration_rejected: int = 0
    searched: int = 0
    slip_scans: int = 0
    submaps_closed: int = 0
    gps_priors: int = 0


class LocalSlam:
    """The local SLAM front-end of one robot (see the module docstring)."""

    def __init__(
        self,
        robot: str,
        options: LocalSlamOptions | None = None,
        datum: tuple[float, float] | None = None,
    ) -> None:
        if not robot:
            raise ValueError("LocalSlam needs a robot name")
        self.robot = robot
        self.options = options or LocalSlamOptions()
        o = self.options
        self.registration = ScanRegistration(o.registration)
        self.motion = MotionModel(o.ekf)
        self.ekf = PoseEkf(o.ekf)
        self.gps = GpsFilter(datum, o.gps) if datum is not None else None
        self.stats = FrontendStats()
        self._half_extent = o.grid.max_range + o.close_distance + 1.0
        self._seq = -1
        self._chain_origin = np.zeros(3)  # current submap origin in the dead-reckoned chain
        self._travelled_total = 0.0
        self._last_stamp = -np.inf
        self._odom_history: deque[Odometry] = deque()
        self._anchor: tuple[float, NDArray[np.float64]] | None = None
        self._imu: Imu | None = None
        self._gyro_accum = 0.0
        self._gyro_valid = False
        self._slip = False
        self._movers = np.zeros((0, 2))
        self._mover_radius = 0.5
        self._mover_stamp = -np.inf
        self._scan_stamp = -np.inf
        self._open_submap(stamp=0.0, reference=None)

    # ------------------------------------------------------------------ public API
    @property
    def submap_id(self) -> SubmapId:
        return SubmapId(self.robot, self._seq)

    def current_pose(self) -> tuple[SubmapId, NDArray[np.float64]]:
        """The current submap and the robot's pose in it."""
        return self.submap_id, self.ekf.x.copy()

    def current_covariance(self) -> NDArray[np.float64]:
        return self.ekf.P.copy()

    def chain_pose(self) -> NDArray[np.float64]:
        """The robot's dead-reckoned pose in this robot's chain frame (first submap's origin)."""
        return compose(self._chain_origin, self.ekf.x)

    def render(self, closed: bool = False) -> Submap:
        """The current submap's grid as it stands (does not count as a revision)."""
        return self.grid.render(self.submap_id, self._last_stamp_or_zero(), closed, self._revision)

    def add(self, reading: SensorReading) -> list[Event]:
        """Consume one reading; returns the events it caused (often none)."""
        if not isinstance(reading, _READING_TYPES):
            raise TypeError(f"LocalSlam cannot use a {type(reading).__name__}")
        stamp = float(reading.stamp)
        if not np.isfinite(stamp):
            raise ValueError(f"{type(reading).__name__} reading has a non-finite stamp {stamp!r}")
        if stamp < self._last_stamp - 1e-6:
            raise ValueError(
                f"{type(reading).__name__} at {stamp:.6f} s is older than the previous reading "
                f"({self._last_stamp:.6f} s): readings must come in stamp order"
            )
        if isinstance(reading, LaserScan):
            events = self._on_scan(reading)
        elif isinstance(reading, Odometry):
            events = self._on_odometry(reading)
        elif isinstance(reading, Imu):
            events = self._on_imu(reading)
        elif isinstance(reading, GpsFix):
            events = self._on_gps(reading)
        elif isinstance(reading, Compass):
            if self.gps is not None:
                self.gps.on_compass(reading)
            events = []
        elif isinstance(reading, TerrainProfile):
            events = self._on_terrain(reading)
        elif isinstance(reading, KnownMovers):
            events = self._on_movers(reading)
        else:
            raise TypeError(f"LocalSlam cannot use a {type(reading).__name__}")
        self._last_stamp = max(self._last_stamp, stamp)
        return events

    def finish(self) -> list[Event]:
        """Close the open submap at the end of a log (no successor, no constraint)."""
        if self.grid.scans == 0:
            return []
        final = self._emit_revision(closed=True)
        self.stats.submaps_closed += 1
        return [SubmapUpdated(final), SubmapClosed(final)]

    # ------------------------------------------------------------------ motion
    def _on_odometry(self, odo: Odometry) -> list[Event]:
        pose = np.asarray(odo.pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"Odometry at {odo.stamp:.6f} s has a bad pose {odo.pose!r}")
        history = self._odom_history
        history.append(odo)
        baseline = self.options.velocity_baseline
        while len(history) >= 2 and history[1].stamp <= odo.stamp - baseline:
            history.popleft()  # keep the newest reading at least ``baseline`` old, and newer
        anchor = self._anchor
        self._anchor = (odo.stamp, pose)
        if anchor is None:
            self._gyro_accum, self._gyro_valid = 0.0, False
            return []
        self._predict(relative(anchor[1], pose), odo.stamp - anchor[0])
        return []

    def _predict(self, delta: NDArray[np.float64], dt: float) -> None:
        gyro = self._gyro_accum if self._gyro_valid else None
        self._gyro_accum, self._gyro_valid = 0.0, False
        self.ekf.predict(self.motion.increment(delta, gyro, dt, self._slip))

    def _advance_to(self, stamp: float) -> None:
        """Predict up to a scan's stamp by extrapolating the odometry's velocity (measured over
        at least ``velocity_baseline``).

        Odometry and laser run on their own clocks (CARMEN logs: 5-10 Hz odometry). The scan
        must be registered from the pose at its own stamp, and the next odometry increment must
        then start from that same instant, or the part of it before the scan would be counted
        twice. The anchor remembers which odometry pose the EKF state corresponds to.
        """
        anchor, history = self._anchor, self._odom_history
        if anchor is None or len(history) < 2:
            return
        prev, last = history[0], history[-1]
        dt = stamp - anchor[0]
        span = last.stamp - prev.stamp
        if not (0.0 < dt <= self.options.max_odometry_extrapolation) or \
                prev.stamp > last.stamp - self.options.velocity_baseline:
            return  # (the same comparison as the history's, so float rounding agrees)
        rate = relative(np.asarray(prev.pose, dtype=np.float64),
                        np.asarray(last.pose, dtype=np.float64)) / span
        delta = rate * dt
        self._predict(delta, dt)
        self._anchor = (stamp, compose(anchor[1], delta))

    def _on_imu(self, imu: Imu) -> list[Event]:
        vals = (imu.yaw_rate, imu.roll, imu.pitch)
        if not all(np.isfinite(v) for v in vals):
            raise ValueError(f"Imu at {imu.stamp:.6f} s has non-finite values {vals!r}")
        prev, self._imu = self._imu, imu
        if prev is not None and 0.0 <= imu.stamp - prev.stamp < 0.5:
            self._gyro_accum += 0.5 * (prev.yaw_rate + imu.yaw_rate) * (imu.stamp - prev.stamp)
            self._gyro_valid = True
        self._slip = max(abs(imu.roll), abs(imu.pitch)) > self.options.ekf.slip_tilt
        return []

    # ------------------------------------------------------------------ laser
    def _on_scan(self, scan: LaserScan) -> list[Event]:
        o = self.options
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        if ranges.ndim != 1:
            raise ValueError(f"LaserScan at {scan.stamp:.6f} s: ranges must be 1-D")
        self.stats.scans += 1
        if self._slip:
            self.stats.slip_scans += 1
        sx, sy, st = scan.sensor_pose
        angles = scan.angles + st
        dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # robot frame
        valid = scan.valid_mask()
        r = np.where(valid, ranges, 0.0)
        ends = np.array([sx, sy]) + dirs * r[:, None]  # robot frame endpoints
        moving = self._mover_mask(ends, scan.stamp) & valid
        self._advance_to(scan.stamp)

        # register against the submap
        hit = valid & ~moving
        step = self.ekf.x[:2] - self._scan_pose[:2]
        far_apart = bool(np.hypot(step[0], step[1]) > o.registration.rebuild_distance)
        if len(self.reference) and self.reference.tree is not None:
            pts = self.registration.prepare(ends[hit])
            res = self.registration.register(pts, self.reference, self.ekf.x, self.ekf.P,
                                             far_apart=far_apart)
            if res.searched:
                self.stats.searched += 1
            if res.ok:
                if self.ekf.update_pose(res.pose, res.covariance, self._slip):
                    self.stats.registered += 1
                else:
                    self.stats.registration_rejected += 1
            else:
                self.stats.registration_failed += 1
        prev_pose = self._scan_pose
        pose = self.ekf.x.copy()
        self._scan_pose = pose
        step = relative(prev_pose, pose)
        self._travelled += float(np.hypot(step[0], step[1]))
        self._turned += abs(float(step[2]))
        self._travelled_total += float(np.hypot(step[0], step[1]))

        no_return = ~valid & ~(np.isfinite(ranges) & (ranges <= scan.range_min))
        free = np.where(valid, r - o.grid.free_stop, 0.0)
        free = np.where(moving, r - self._mover_radius, free)
        missing = min(scan.range_max, o.grid.max_range, o.grid.missing_data_ray_length)
        free = np.where(no_return, missing, free)
        ref_hit = hit & (r <= o.registration.reference_max_range)
        grid_hit = r[ref_hit] <= o.grid.max_range
        scan_data = ((sx, sy), dirs, free, ends[ref_hit], grid_hit, far_apart)
        self._integrate(pose, *scan_data)
        self._scan_stamp = scan.stamp

        events: list[Event] = []
        if self._travelled >= o.close_distance or self._turned >= o.close_rotation:
            events += self._close_and_open(scan.stamp, scan_data)
        elif scan.stamp - self._last_update >= o.update_period:
            self._last_update = scan.stamp
            events.append(SubmapUpdated(self._emit_revision(closed=False)))
        return events

    def _integrate(
        self, pose: NDArray[np.float64], sensor_xy: tuple[float, float],
        dirs_robot: NDArray[np.float64], free: NDArray[np.float64],
        hits_robot: NDArray[np.float64], grid_hit: NDArray[np.bool_], far_apart: bool,
    ) -> None:
        """Integrate a scan at ``pose``: free space and the ``grid_hit`` hits into the grid,
        every hit (in beam order) into the registration reference, isolated far returns too
        where the scan is ``far_apart`` from the last (``RegistrationOptions.far_range``)."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = np.array([[c, -s], [s, c]])
        origin = transform_points(pose, np.array([sensor_xy]))[0]
        hits = transform_points(pose, hits_robot)
        self.grid.insert_scan(origin, dirs_robot @ rot.T, free, hits[grid_hit])
        normals, is_line, supported = scan_normals(hits, origin, self.options.registration)
        if far_apart:
            far = self.options.registration.far_range
            supported |= np.einsum("ni,ni->n", hits - origin, hits - origin) > far * far
        self.reference.add(hits[supported], normals[supported], is_line[supported])
        if self.reference.needs_rebuild() or self._moved_since_rebuild(pose):
            keep = ~self.grid.is_seen_through(self.reference.points)
            self.reference.rebuild(keep)
            self._rebuilt_at = pose.copy()

    def _moved_since_rebuild(self, pose: NDArray[np.float64]) -> bool:
        """Whether ``pose`` is more than ``RegistrationOptions.rebuild_distance`` from the
        pose of the last reference rebuild."""
        step = self._rebuilt_at[:2] - pose[:2]
        return bool(np.hypot(step[0], step[1]) > self.options.registration.rebuild_distance)

    def _mover_mask(self, ends_robot: NDArray[np.float64], stamp: float) -> NDArray[np.bool_]:
        if len(self._movers) == 0 or stamp - self._mover_stamp > self.options.mover_timeout:
            return np.zeros(len(ends_robot), dtype=bool)
        movers = transform_points(inverse(self.ekf.x), self._movers)  # into the robot frame
        d2 = ((ends_robot[:, None, :] - movers[None, :, :]) ** 2).sum(axis=-1)
        return (d2 <= self._mover_radius**2).any(axis=1)

    def _on_movers(self, km: KnownMovers) -> list[Event]:
        pos = np.asarray(km.positions, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(pos)) or not (km.radius > 0):
            raise ValueError(f"KnownMovers at {km.stamp:.6f} s: positions must be finite and "
                             f"radius positive (radius={km.radius!r})")
        self._movers = transform_points(self.ekf.x, pos)  # store in the submap frame
        self._mover_radius = float(km.radius)
        self._mover_stamp = km.stamp
        return []

    def _on_terrain(self, tp: TerrainProfile) -> list[Event]:
        mid, cost = vertical_cost(tp.distances, tp.heights, self.options.grid)
        if len(mid):
            pts = transform_points(self.ekf.x, np.stack([mid, np.zeros_like(mid)], axis=-1))
            self.grid.insert_vertical(pts, cost)
        return []

    # ------------------------------------------------------------------ GPS
    def _on_gps(self, fix: GpsFix) -> list[Event]:
        if self.gps is None:
            return []
        decision = self.gps.on_fix(fix, self.chain_pose(), self._travelled_total)
        if not decision.accepted or self._has_prior:
            return []
        z, info = origin_prior(decision.pose, decision.covariance, self.ekf.x)
        self._has_prior = True
        self.stats.gps_priors += 1
        return [GpsPrior(self.submap_id, z, info, stamp=fix.stamp)]

    # ------------------------------------------------------------------ submaps
    def _open_submap(self, stamp: float, reference: ReferenceCloud | None) -> None:
        self._seq += 1
        self.grid = LogOddsGrid(self._half_extent, self.options.grid)
        self.reference = reference if reference is not None else ReferenceCloud(
            self.options.registration)
        self.ekf.reset()
        self._scan_pose = np.zeros(3)
        self._rebuilt_at = np.zeros(3)
        self._travelled = 0.0
        self._turned = 0.0
        self._revision = 0
        self._last_update = stamp
        self._has_prior = False

    def _emit_revision(self, closed: bool) -> Submap:
        self._revision += 1
        return self.grid.render(self.submap_id, self._last_stamp_or_zero(), closed,
                                self._revision)

    def _last_stamp_or_zero(self) -> float:
        return float(self._scan_stamp) if np.isfinite(self._scan_stamp) else 0.0

    def _close_and_open(self, stamp: float, scan_data: tuple) -> list[Event]:
        o = self.options
        closed_id = self.submap_id
        final = self._emit_revision(closed=True)
        z = self.ekf.x.copy()
        floor = np.diag([o.constraint_sigma_floor[0] ** 2] * 2 + [o.constraint_sigma_floor[1] ** 2])
        info = np.linalg.inv(self.ekf.P + floor)
        info = 0.5 * (info + info.T)
        self.stats.submaps_closed += 1

        # carry the reference points near the new origin over, in the new frame
        ref = self.reference
        if ref.needs_rebuild() or len(ref.points) == 0:
            ref.rebuild()
        dist = np.hypot(ref.points[:, 0] - z[0], ref.points[:, 1] - z[1])
        seeded = ref.subset(dist <= o.carry_over_radius, inverse(z))
        self._chain_origin = compose(self._chain_origin, z)
        self._open_submap(stamp, seeded)
        # the scan that closed the old submap is the first scan of the new one, at its origin
        self._integrate(np.zeros(3), *scan_data)
        new_id = self.submap_id
        return [
            SubmapUpdated(final),
            SubmapClosed(final),
            OdometryConstraint(closed_id, new_id, z, info, stamp=stamp),
        ]

