"""The fleet simulator: every robot's sensors, generated in vectorised one-second chunks.

Each chunk computes all robots' true poses at every sensor stamp, casts all laser scans of the
chunk in one call (static walls plus the other robots and the moving objects), applies the noise
models, and emits readings merged in stamp order. Every robot owns its random streams, drawn in
the same order whether the fleet or that robot alone is simulated, so ``readings(robot)`` yields
exactly what ``run()`` yields for that robot.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.signal import lfilter

from agent.geometry import compose, relative, wrap_angle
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
from agent.sim.movers import Mover
from agent.sim.options import SensorOptions
from agent.sim.raycast import BeamPattern, SegmentIndex, box_segments, cast
from agent.sim.routes import Trajectory
from agent.sim.scenario import Scenario
from agent.sim.world import World

_KIND_ORDER = {Odometry: 0, Imu: 1, Compass: 2, GpsFix: 3, TerrainProfile: 4, KnownMovers: 5,
               LaserScan: 6}
"""At equal stamps, odometry comes before the scan that it localises."""


@dataclass
class GroundTruth:
    """What really happened: true poses at any stamp, the world rasters, movers and features.

    Poses are in the fleet frame (x east, y north, metres from the world origin, whose UTM
    coordinates are ``datum``). Each robot's odometry frame starts at its true start pose, given
    by ``odometry_origin``.
    """

    world: World
    datum: tuple[float, float]
    trajectories: dict[str, Trajectory]
    movers: list[Mover]
    seen: NDArray[np.bool_] | None = None
    """10 cm cells that some simulated laser beam hit (what a map could contain)."""

    def pose(self, robot: str, stamps: NDArray | float) -> NDArray[np.float64]:
        """True fleet-frame pose(s) of ``robot`` at ``stamps`` (linear interpolation)."""
        if robot not in self.trajectories:
            raise KeyError(f"no robot {robot!r}; have {sorted(self.trajectories)}")
        return self.trajectories[robot].pose_at(stamps)

    def odometry_origin(self, robot: str, start: float = 0.0) -> NDArray[np.float64]:
        """Fleet-frame pose of the robot's odometry origin for a run that began at ``start``."""
        return self.pose(robot, start)

    def mover_positions(self, stamps: NDArray) -> dict[str, NDArray[np.float64]]:
        """Centres ``(N, 2)`` of every moving object at ``stamps``."""
        t = np.atleast_1d(np.asarray(stamps, dtype=np.float64))
        return {m.name: m.positions_at(t)[0] for m in self.movers}

    @property
    def occupancy(self) -> NDArray[np.uint8]:
        return self.world.occupancy

    @property
    def vertical(self) -> NDArray[np.uint8]:
        return self.world.vertical

    @property
    def features(self) -> NDArray[np.float64]:
        return self.world.features

    @property
    def resolution(self) -> float:
        return self.world.resolution

    @property
    def origin(self) -> tuple[float, float]:
        return (0.0, 0.0)


@dataclass
class _RobotState:
    """Per-robot noise state carried across chunks."""

    rng_laser: np.random.Generator
    rng_odom: np.random.Generator
    rng_imu: np.random.Generator
    rng_gps: np.random.Generator
    rng_compass: np.random.Generator
    rng_profile: np.random.Generator
    rng_movers: np.random.Generator
    odom_scale: float
    yaw_rate_bias: float
    compass_bias: float
    last_true: NDArray = field(default_factory=lambda: np.zeros(3))
    odom_pose: NDArray = field(default_factory=lambda: np.zeros(3))
    gps_error: NDArray = field(default_factory=lambda: np.zeros(2))


def _stamps(rate: float, phase: float, t0: float, t1: float) -> NDArray[np.float64]:
    """Sensor stamps ``phase + n / rate`` in ``[t0, t1)``."""
    n0 = int(np.ceil((t0 - phase) * rate - 1e-9))
    n1 = int(np.ceil((t1 - phase) * rate - 1e-9))
    return phase + np.arange(max(n0, 0), max(n1, 0)) / rate


class FleetSimulator:
    """Simulate a scenario's fleet: ``run(duration)`` yields ``(robot, reading)`` in stamp order.

    Every call starts afresh (at ``start``, default t = 0) with the same seed, so runs are
    reproducible; consume the generator lazily to feed a simulated clock.
    ``readings(robot, duration)`` yields one robot's readings only (the same ones ``run`` gives
    it). Readings are computed ``chunk`` seconds at a time (the noise draws depend on it, so
    keep the default when comparing runs). Each robot's sensors fire at ``phase + n / rate``
    with a per-robot phase, so odometry has a reading at every scan stamp.
    """

    def __init__(self, scenario: Scenario, seed: int = 0,
                 sensors: SensorOptions | None = None, robots: list[str] | None = None,
                 chunk: float = 5.0) -> None:
        self.scenario = scenario
        self.seed = int(seed)
        self.options = sensors or SensorOptions()
        names = scenario.robot_names
        if robots is not None:
            unknown = sorted(set(robots) - set(names))
            if unknown:
                raise ValueError(f"scenario {scenario.name!r} has no robots {unknown}; "
                                 f"it has {names}")
        self.robots = list(robots) if robots is not None else names
        self.chunk = float(chunk)
        world = scenario.world
        lo = self.options.laser
        self.pattern = BeamPattern(lo.angle_min, lo.increment, lo.count, lo.range_max)
        self.index = SegmentIndex(world.segments, world.width, world.height, reach=lo.range_max)
        beam_angles = lo.angle_min + lo.increment * np.arange(lo.count)
        self._beam_dirs = (np.cos(beam_angles), np.sin(beam_angles))
        # Distance (m) from each terrain cell to the nearest GPS-denied cell: sky-view loss.
        tr = world.terrain_resolution
        self._indoor_distance = (ndimage.distance_transform_edt(~world.indoor_mask) * tr
                                 if world.indoor_mask.any()
                                 else np.full(world.indoor_mask.shape, np.inf))
        self.ground_truth = GroundTruth(world=world, datum=scenario.datum,
                                        trajectories={n: scenario.trajectories[n]
                                                      for n in names},
                                        movers=list(scenario.movers),
                                        seen=np.zeros(world.occupancy.shape, dtype=bool))
        # Fixed phases so the robots' sensors interleave instead of firing in lock-step.
        self._phase = {name: (0.0137 * (k + 1)) % 0.05 for k, name in enumerate(names)}

    @property
    def duration(self) -> float:
        return self.scenario.duration

    # ----------------------------------------------------------------- public iteration
    def run(self, duration: float | None = None, start: float = 0.0
            ) -> Iterator[tuple[str, SensorReading]]:
        """Every selected robot's readings in stamp order (ties: robot order, odometry first),
        for ``duration`` seconds (default: until the last route ends) from ``start``. Each
        robot's odometry frame is its true pose at ``start``."""
        yield from self._iterate(self.robots, duration, start)

    def readings(self, robot: str, duration: float | None = None, start: float = 0.0
                 ) -> Iterator[SensorReading]:
        """One robot's readings in stamp order (identical to that robot's share of ``run``)."""
        if robot not in self.scenario.robot_names:
            raise ValueError(f"no robot {robot!r} in scenario {self.scenario.name!r}")
        for _, reading in self._iterate([robot], duration, start):
            yield reading

    def observe(self, duration: float | None = None, start: float = 0.0) -> NDArray[np.bool_]:
        """Fill ``ground_truth.seen`` by casting the selected robots' scans only (no noise, no
        other sensors, no reading objects): the observable walls for map recall, several times
        faster than a full ``run``. Returns the seen raster."""
        end = self.duration if duration is None else start + float(duration)
        lo = self.options.laser
        t0 = float(start)
        while t0 < end - 1e-12:
            t1 = min(t0 + self.chunk, end)
            names, stamps = [], []
            for name in self.robots:
                st = _stamps(lo.rate, self._phase[name], t0, t1)
                names.extend([name] * len(st))
                stamps.append(st)
            stamp = np.concatenate(stamps)
            if len(stamp):
                base = np.concatenate([self.scenario.trajectories[n].pose_at(st)
                                       for n, st in zip(self.robots, stamps, strict=True)])
                sensor = compose(base, np.asarray(lo.mount))
                owner, seg = self.index.candidates(sensor[:, :2])
                static = cast(sensor, self.pattern, owner, self.index.segments[seg])
                dyn_owner, dyn_seg = self._dynamic_segments(names, stamp, sensor)
                self._mark_seen(sensor, static, cast(sensor, self.pattern, dyn_owner, dyn_seg))
            t0 = t1
        return self.ground_truth.seen

    def _iterate(self, robots: list[str], duration: float | None, start: float
                 ) -> Iterator[tuple[str, SensorReading]]:
        if start < 0 or (duration is not None and duration < 0):
            raise ValueError(f"start ({start}) and duration ({duration}) must be >= 0")
        end = self.duration if duration is None else start + float(duration)
        states = {name: self._new_state(name, start) for name in robots}
        t0 = float(start)
        while t0 < end - 1e-12:
            t1 = min(t0 + self.chunk, end)
            batch = self._chunk(robots, states, t0, t1)
            batch.sort(key=lambda item: item[0])
            for _, name, reading in batch:
                yield name, reading
            t0 = t1

    # ----------------------------------------------------------------- state
    def _new_state(self, name: str, start: float) -> _RobotState:
        k = self.scenario.robot_names.index(name)
        root = np.random.SeedSequence([self.seed, k, 0x5EED])
        rngs = [np.random.default_rng(s) for s in root.spawn(8)]
        o = self.options
        traj = self.scenario.trajectories[name]
        return _RobotState(
            rng_laser=rngs[0], rng_odom=rngs[1], rng_imu=rngs[2], rng_gps=rngs[3],
            rng_compass=rngs[4], rng_profile=rngs[5], rng_movers=rngs[6],
            odom_scale=1.0 + o.odometry.scale_bias_sigma * rngs[7].standard_normal(),
            yaw_rate_bias=o.imu.yaw_rate_bias_sigma * rngs[7].standard_normal(),
            compass_bias=o.compass.bias_sigma * rngs[7].standard_normal(),
            last_true=traj.pose_at(start),
            odom_pose=np.zeros(3),
            gps_error=o.gps.sigma * rngs[7].standard_normal(2),
        )

    # ----------------------------------------------------------------- one chunk
    def _chunk(self, robots: list[str], states: dict[str, _RobotState], t0: float,
               t1: float) -> list[tuple[tuple, str, SensorReading]]:
        out: list[tuple[tuple, str, SensorReading]] = []
        order = {name: k for k, name in enumerate(self.scenario.robot_names)}

        def emit(name: str, reading: SensorReading, _append=out.append, _kind=_KIND_ORDER) -> None:
            _append(((reading.stamp, order[name], _kind[type(reading)]), name, reading))

        self._lasers(robots, states, t0, t1, emit)
        for name in robots:
            st = states[name]
            traj = self.scenario.trajectories[name]
            phase = self._phase[name]
            self._odometry(name, st, traj, _stamps(self.options.odometry.rate, phase, t0, t1),
                           emit)
            self._imu(name, st, traj, _stamps(self.options.imu.rate, phase, t0, t1), emit)
            self._gps(name, st, traj, _stamps(self.options.gps.rate, phase, t0, t1), emit)
            self._compass(name, st, traj, _stamps(self.options.compass.rate, phase, t0, t1),
                          emit)
            self._profiler(name, st, traj, _stamps(self.options.profiler.rate, phase, t0, t1),
                           emit)
            self._known_movers(name, st, traj,
                               _stamps(self.options.known_movers.rate, phase, t0, t1), emit)
        return out

    def _lasers(self, robots, states, t0, t1, emit) -> None:
        lo = self.options.laser
        names, stamps = [], []
        for name in robots:
            s = _stamps(lo.rate, self._phase[name], t0, t1)
            names.extend([name] * len(s))
            stamps.append(s)
        if not names:
            return
        stamp = np.concatenate(stamps)
        base = np.concatenate([self.scenario.trajectories[n].pose_at(s)
                               for n, s in zip(robots, stamps, strict=True)])
        sensor = compose(base, np.asarray(lo.mount))
        owner, seg = self.index.candidates(sensor[:, :2])
        static = cast(sensor, self.pattern, owner, self.index.segments[seg])
        dyn_owner, dyn_seg = self._dynamic_segments(names, stamp, sensor)
        dynamic = cast(sensor, self.pattern, dyn_owner, dyn_seg)
        self._mark_seen(sensor, static, dynamic)
        ranges = np.minimum(static, dynamic)
        # Noise for all robots at once; each robot's block drawn from its own stream (so one
        # robot alone gets the same readings). inf (no hit) + noise stays inf, then clips.
        noise = np.empty(ranges.shape, dtype=np.float32)
        start = 0
        for name, s in zip(robots, stamps, strict=True):
            rng = states[name].rng_laser
            rng.standard_normal(dtype=np.float32, out=noise[start:start + len(s)])
            start += len(s)
        r = ranges + noise * np.float32(lo.range_noise)
        np.minimum(r, np.float32(lo.range_max), out=r)
        np.maximum(r, np.float32(lo.range_min), out=r)
        start = 0
        for name, s in zip(robots, stamps, strict=True):
            block = r[start:start + len(s)]
            start += len(s)
            rng = states[name].rng_laser
            # Dropouts: draw how many beams drop, then which (cheaper than one draw per beam).
            drops = rng.binomial(block.size, lo.dropout)
            block.reshape(-1)[rng.integers(0, block.size, drops)] = lo.range_max
            for stamp_k, ranges_k in zip(s.tolist(), block, strict=True):
                emit(name, LaserScan(stamp=stamp_k, ranges=ranges_k, angle_min=lo.angle_min,
                                     angle_increment=lo.increment, range_max=lo.range_max,
                                     range_min=lo.range_min, sensor_pose=lo.mount))

    def _dynamic_segments(self, names: list[str], stamp: NDArray, sensor: NDArray
                          ) -> tuple[NDArray, NDArray]:
        """Box sides of every other robot and every mover near each scan."""
        o = self.options
        all_names = self.scenario.robot_names
        centres, headings, sizes, who = [], [], [], []
        for k, other in enumerate(all_names):
            p = self.scenario.trajectories[other].pose_at(stamp)
            centres.append(p[:, :2])
            headings.append(p[:, 2])
            sizes.append((o.robot_length, o.robot_width))
            who.append(k)
        for m in self.scenario.movers:
            xy, h = m.positions_at(stamp)
            centres.append(xy)
            headings.append(h)
            sizes.append((m.length, m.width))
            who.append(-1)
        if not centres:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4))
        scan_robot = np.array([all_names.index(n) for n in names])
        owners, segs = [], []
        for c, h, (length, width), k in zip(centres, headings, sizes, who, strict=True):
            near = np.hypot(*(c - sensor[:, :2]).T) < o.laser.range_max + length
            near &= scan_robot != k
            idx = np.flatnonzero(near)
            if len(idx) == 0:
                continue
            sides = box_segments(c[idx], h[idx], length, width)
            owners.append(np.repeat(idx, 4))
            segs.append(sides.reshape(-1, 4))
        if not owners:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4))
        return np.concatenate(owners), np.concatenate(segs)

    def _mark_seen(self, sensor: NDArray, static: NDArray, dynamic: NDArray) -> None:
        """Mark the wall cells the beams hit. Every other scan is enough (a wall is in view for
        many scans) and halves the cost."""
        sensor, static, dynamic = sensor[::2], static[::2], dynamic[::2]
        hit = np.isfinite(static) & (static < self.pattern.range_max) & (static <= dynamic)
        rows, beams = np.nonzero(hit)
        if len(rows) == 0:
            return
        # Beam directions by rotating the fixed beam fan with each scan's heading (no trig per
        # hit); 1 cm beyond the face lands inside the wall's cell.
        ux, uy = self._beam_dirs
        c, s = np.cos(sensor[:, 2])[rows], np.sin(sensor[:, 2])[rows]
        r = static[rows, beams] + 0.01
        x = sensor[rows, 0] + r * (c * ux[beams] - s * uy[beams])
        y = sensor[rows, 1] + r * (s * ux[beams] + c * uy[beams])
        seen = self.ground_truth.seen
        res = self.scenario.world.resolution
        col = np.clip((x / res).astype(np.int64), 0, seen.shape[1] - 1)
        row = np.clip((y / res).astype(np.int64), 0, seen.shape[0] - 1)
        seen[row, col] = True

    def _odometry(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        oo = self.options.odometry
        true = traj.pose_at(stamps)
        prev = np.vstack([st.last_true[None, :], true[:-1]])
        d = relative(prev, true)
        dist = np.hypot(d[:, 0], d[:, 1])
        cost = self.scenario.world.vertical_at(true[:, :2])
        slip = 1.0 + oo.slip_gain * cost
        rng = st.rng_odom
        n = rng.standard_normal((len(stamps), 3))
        scale = st.odom_scale * (1.0 - oo.slip_loss * cost)
        dx = d[:, 0] * scale + n[:, 0] * oo.trans_noise * dist * slip
        dy = d[:, 1] * scale + n[:, 1] * oo.trans_noise * dist * slip * 0.5
        dth = d[:, 2] + n[:, 2] * (oo.rot_noise * dist + oo.turn_noise * np.abs(d[:, 2])) * slip
        theta = st.odom_pose[2] + np.cumsum(dth)
        theta_prev = np.r_[st.odom_pose[2], theta[:-1]]
        c, s = np.cos(theta_prev), np.sin(theta_prev)
        x = st.odom_pose[0] + np.cumsum(c * dx - s * dy)
        y = st.odom_pose[1] + np.cumsum(s * dx + c * dy)
        theta = wrap_angle(theta)
        st.odom_pose = np.array([x[-1], y[-1], theta[-1]])
        st.last_true = true[-1]
        for stamp, xk, yk, tk in zip(stamps.tolist(), x.tolist(), y.tolist(), theta.tolist(),
                                     strict=True):
            emit(name, Odometry(stamp=stamp, pose=(xk, yk, tk)))

    def _tilt(self, pose: NDArray) -> tuple[NDArray, NDArray]:
        """Roll and pitch (REP-103: roll > 0 left side up, pitch > 0 nose down) from the terrain
        under a 0.6 m x 0.5 m footprint."""
        w = self.scenario.world
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        xy = pose[:, :2]
        fwd, left = np.stack([c, s], -1), np.stack([-s, c], -1)
        dz_f = w.elevation_at(xy + 0.3 * fwd) - w.elevation_at(xy - 0.3 * fwd)
        dz_l = w.elevation_at(xy + 0.25 * left) - w.elevation_at(xy - 0.25 * left)
        return np.arctan2(dz_l, 0.5), -np.arctan2(dz_f, 0.6)

    def _imu(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        io = self.options.imu
        _, yaw_rate = traj.velocity_at(stamps)
        roll, pitch = self._tilt(traj.pose_at(stamps))
        n = st.rng_imu.standard_normal((len(stamps), 3))
        yr = yaw_rate + st.yaw_rate_bias + n[:, 0] * io.yaw_rate_noise
        roll = roll + n[:, 1] * io.tilt_noise
        pitch = pitch + n[:, 2] * io.tilt_noise
        for stamp, a, b, c in zip(stamps.tolist(), yr.tolist(), roll.tolist(), pitch.tolist(),
                                  strict=True):
            emit(name, Imu(stamp=stamp, yaw_rate=a, roll=b, pitch=c))

    def _gps(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        go = self.options.gps
        w = self.scenario.world
        true = traj.pose_at(stamps)
        rng = st.rng_gps
        m = len(stamps)
        white = rng.standard_normal((m, 2))
        jitter = rng.standard_normal((m, 2))
        outlier_u = rng.random(m)
        outlier_dir = rng.uniform(-np.pi, np.pi, m)
        outlier_mag = rng.uniform(*go.multipath_offset, m)
        # First-order Gauss-Markov error: e_k = a e_{k-1} + sqrt(1 - a^2) sigma w_k.
        a = np.exp(-1.0 / (go.rate * go.correlation_time))
        b = np.sqrt(1.0 - a * a) * go.sigma
        err = np.empty((m, 2))
        for axis in range(2):
            err[:, axis], _ = lfilter([b], [1.0, -a], white[:, axis],
                                      zi=[a * st.gps_error[axis]])
        st.gps_error = err[-1].copy()
        row, col = w.terrain_index(true[:, :2])
        indoor = w.indoor_mask[row, col]
        near = np.clip(1.0 - self._indoor_distance[row, col] / go.near_building, 0.0, 1.0)
        hdop = go.hdop_base * (1.0 + 1.5 * near) * (1.0 + 0.1 * np.abs(jitter[:, 0]))
        sats = np.clip(np.round(go.satellites_base - 4.0 * near + jitter[:, 1]), 4, 14)
        outlier = outlier_u < go.multipath_probability + go.multipath_near_building * near
        e = err * hdop[:, None] / go.hdop_base
        e += outlier[:, None] * outlier_mag[:, None] * np.stack(
            [np.cos(outlier_dir), np.sin(outlier_dir)], -1)
        east = self.scenario.datum[0] + true[:, 0] + e[:, 0]
        north = self.scenario.datum[1] + true[:, 1] + e[:, 1]
        for k in range(m):
            if indoor[k]:
                emit(name, GpsFix(stamp=float(stamps[k]), easting=float("nan"),
                                  northing=float("nan"), hdop=99.0,
                                  satellites=int(min(sats[k], 3) // 2), fix=False))
            else:
                emit(name, GpsFix(stamp=float(stamps[k]), easting=float(east[k]),
                                  northing=float(north[k]), hdop=float(round(hdop[k], 2)),
                                  satellites=int(sats[k]), fix=True))

    def _compass(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        co = self.options.compass
        true = traj.pose_at(stamps)
        n = st.rng_compass.standard_normal(len(stamps))
        deflect = self.scenario.world.compass_deflection(true[:, :2])
        heading = wrap_angle(true[:, 2] + st.compass_bias + co.noise * n + deflect)
        for stamp, h in zip(stamps.tolist(), heading.tolist(), strict=True):
            emit(name, Compass(stamp=stamp, heading=h))

    def _profiler(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        po = self.options.profiler
        w = self.scenario.world
        true = traj.pose_at(stamps)
        d = np.asarray(po.distances, dtype=np.float64)
        c, s = np.cos(true[:, 2]), np.sin(true[:, 2])
        pts = np.stack([true[:, 0:1] + c[:, None] * d, true[:, 1:2] + s[:, None] * d], -1)
        h = w.elevation_at(pts) - w.elevation_at(true[:, :2])[:, None]
        h = (h + po.noise * st.rng_profile.standard_normal(h.shape)).astype(np.float32)
        dist32 = d.astype(np.float32)
        for stamp, hk in zip(stamps.tolist(), h, strict=True):
            emit(name, TerrainProfile(stamp=stamp, distances=dist32, heights=hk))

    def _known_movers(self, name, st: _RobotState, traj: Trajectory, stamps, emit) -> None:
        if len(stamps) == 0:
            return
        ko = self.options.known_movers
        me = traj.pose_at(stamps)
        others = [self.scenario.trajectories[o].pose_at(stamps)
                  for o in self.scenario.robot_names if o != name]
        if others:
            rel = relative(me[None, :, :], np.stack(others))[..., :2]     # (R-1, N, 2)
        else:
            rel = np.zeros((0, len(stamps), 2))
        noise = ko.noise * st.rng_movers.standard_normal(rel.shape)
        rel = rel + noise
        for k in range(len(stamps)):
            p = rel[:, k, :]
            p = p[np.hypot(p[:, 0], p[:, 1]) < ko.range]
            emit(name, KnownMovers(stamp=float(stamps[k]), positions=p, radius=ko.radius))
