"""Simulation logs on disk: one msgpack + zstandard stream per robot, plus ground truth.

Layout of a log directory::

    meta.json            scenario, seed, duration, robots, datum, sensor options, world zones
    <robot>.msgpack.zst  that robot's readings in stamp order, one msgpack array per reading
    ground_truth.npz     dense true trajectories, world rasters, features, seen cells

Each record is ``[kind, stamp, ...]`` with arrays as little-endian bytes, so a reader needs only
msgpack and NumPy. ``read_log(dir, robot)`` yields the same ``agent.sensors`` readings the
simulator produced; ``read_ground_truth(dir)`` rebuilds the :class:`GroundTruth`.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import zstandard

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
from agent.sim.fleet import FleetSimulator, GroundTruth
from agent.sim.movers import Mover
from agent.sim.routes import Trajectory
from agent.sim.world import InterferenceZone, Ramp, RoughPatch, World

FORMAT = "magicmap-sim-log"
VERSION = 1
END = "END"
"""Kind of the last record of every stream, holding the reading count: a stream without it was
cut short (a crash while writing, a truncated copy) and reading it raises LogError."""


class LogError(ValueError):
    """A log directory or record that cannot be read; the message names the file and why."""


def _f32(a) -> bytes:
    return np.asarray(a, dtype="<f4").tobytes()


def encode(reading: SensorReading) -> list:
    """One reading as a msgpack-ready list."""
    if isinstance(reading, LaserScan):
        return ["L", reading.stamp, _f32(reading.ranges), reading.angle_min,
                reading.angle_increment, reading.range_max, reading.range_min,
                list(reading.sensor_pose)]
    if isinstance(reading, Odometry):
        return ["O", reading.stamp, *reading.pose]
    if isinstance(reading, Imu):
        return ["I", reading.stamp, reading.yaw_rate, reading.roll, reading.pitch]
    if isinstance(reading, GpsFix):
        return ["G", reading.stamp, reading.easting, reading.northing, reading.hdop,
                reading.satellites, reading.fix]
    if isinstance(reading, Compass):
        return ["C", reading.stamp, reading.heading]
    if isinstance(reading, TerrainProfile):
        return ["T", reading.stamp, _f32(reading.distances), _f32(reading.heights)]
    if isinstance(reading, KnownMovers):
        return ["K", reading.stamp, np.asarray(reading.positions, "<f8").tobytes(),
                reading.radius]
    raise TypeError(f"cannot log reading of type {type(reading).__name__}")


def decode(record: list) -> SensorReading:
    """The reading a record encodes; raises LogError (with the reason) on a malformed one."""
    try:
        kind, stamp = record[0], float(record[1])
        if kind == "L":
            return LaserScan(stamp=stamp, ranges=np.frombuffer(record[2], "<f4").copy(),
                             angle_min=float(record[3]), angle_increment=float(record[4]),
                             range_max=float(record[5]), range_min=float(record[6]),
                             sensor_pose=tuple(float(v) for v in record[7]))
        if kind == "O":
            return Odometry(stamp=stamp, pose=(float(record[2]), float(record[3]),
                                               float(record[4])))
        if kind == "I":
            return Imu(stamp=stamp, yaw_rate=float(record[2]), roll=float(record[3]),
                       pitch=float(record[4]))
        if kind == "G":
            return GpsFix(stamp=stamp, easting=float(record[2]), northing=float(record[3]),
                          hdop=float(record[4]), satellites=int(record[5]), fix=bool(record[6]))
        if kind == "C":
            return Compass(stamp=stamp, heading=float(record[2]))
        if kind == "T":
            return TerrainProfile(stamp=stamp, distances=np.frombuffer(record[2], "<f4").copy(),
                                  heights=np.frombuffer(record[3], "<f4").copy())
        if kind == "K":
            pos = np.frombuffer(record[2], "<f8").reshape(-1, 2).copy()
            return KnownMovers(stamp=stamp, positions=pos, radius=float(record[3]))
    except (IndexError, KeyError, TypeError, ValueError) as exc:
        raise LogError(f"malformed {str(record)[:20]!r} record: {exc}") from exc
    raise LogError(f"unknown record kind {record[:1]!r}")


def write_log(sim: FleetSimulator, out: str | Path, duration: float | None = None) -> dict:
    """Run ``sim`` for ``duration`` (default: the scenario's) and write a log directory.

    Returns the metadata written to ``meta.json`` (with per-robot reading counts)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    duration = sim.duration if duration is None else float(duration)
    files = {name: open(out / f"{name}.msgpack.zst", "wb") for name in sim.robots}
    # One compressor per stream: a ZstdCompressor cannot interleave several frames.
    writers = {name: zstandard.ZstdCompressor(level=3).stream_writer(f)
               for name, f in files.items()}
    packer = msgpack.Packer(use_bin_type=True)
    counts = dict.fromkeys(sim.robots, 0)
    try:
        for name, reading in sim.run(duration):
            writers[name].write(packer.pack(encode(reading)))
            counts[name] += 1
        for name, w in writers.items():
            w.write(packer.pack([END, counts[name]]))
    finally:
        for w in writers.values():
            w.close()
    sc, gt = sim.scenario, sim.ground_truth
    world = sc.world
    meta = {
        "format": FORMAT, "version": VERSION, "scenario": sc.name, "description": sc.description,
        "seed": sim.seed, "duration": duration, "robots": sim.robots, "counts": counts,
        "all_robots": list(gt.trajectories),
        "datum": list(sc.datum), "utm_zone": sc.utm_zone,
        "sensors": dataclasses.asdict(sim.options),
        "world": {
            "width": world.width, "height": world.height, "resolution": world.resolution,
            "terrain_resolution": world.terrain_resolution,
            "indoor": [np.asarray(p).tolist() for p in world.indoor],
            "ramps": [dataclasses.asdict(r) for r in world.ramps],
            "rough": [dataclasses.asdict(r) for r in world.rough],
            "interference": [dataclasses.asdict(z) for z in world.interference],
        },
        "movers": [dataclasses.asdict(m) for m in sc.movers],
    }
    arrays = {
        "occupancy": world.occupancy, "vertical": world.vertical, "elevation": world.elevation,
        "indoor_mask": world.indoor_mask, "features": world.features,
        "segments": world.segments, "seen": gt.seen,
    }
    for name, traj in gt.trajectories.items():
        arrays[f"traj_{name}_stamps"] = traj.stamps
        arrays[f"traj_{name}_poses"] = traj.poses
    np.savez_compressed(out / "ground_truth.npz", **arrays)
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    return meta


def read_meta(log_dir: str | Path) -> dict:
    path = Path(log_dir) / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise LogError(f"{path}: not a simulation log (no meta.json)") from exc
    except json.JSONDecodeError as exc:
        raise LogError(f"{path}: invalid JSON: {exc}") from exc
    if meta.get("format") != FORMAT:
        raise LogError(f"{path}: format {meta.get('format')!r} is not {FORMAT!r}")
    return meta


def read_log(log_dir: str | Path, robot: str) -> Iterator[SensorReading]:
    """Yield one robot's readings from a log directory, in stamp order."""
    meta = read_meta(log_dir)
    if robot not in meta["robots"]:
        raise LogError(f"{log_dir}: no robot {robot!r}; the log has {meta['robots']}")
    path = Path(log_dir) / f"{robot}.msgpack.zst"
    with open(path, "rb") as f:
        reader = zstandard.ZstdDecompressor().stream_reader(f)
        unpacker = msgpack.Unpacker(reader, raw=False, max_buffer_size=64 << 20)
        index = 0
        ended = False
        try:
            for record in unpacker:
                if ended:
                    raise LogError(f"{path}: data after the end record")
                if isinstance(record, list) and record[:1] == [END]:
                    if len(record) != 2 or record[1] != index:
                        raise LogError(f"{path}: end record says {record[1:]} readings, "
                                       f"read {index}")
                    ended = True
                    continue
                try:
                    yield decode(record)
                except LogError as exc:
                    raise LogError(f"{path}: record {index}: {exc}") from exc
                index += 1
        except (zstandard.ZstdError, msgpack.UnpackException, ValueError) as exc:
            if isinstance(exc, LogError):
                raise
            raise LogError(f"{path}: corrupt after record {index}: {exc}") from exc
        if not ended:
            raise LogError(f"{path}: truncated after record {index} (no end record)")


def read_fleet(log_dir: str | Path) -> Iterator[tuple[str, SensorReading]]:
    """Every robot's readings from a log, merged in stamp order (like FleetSimulator.run)."""
    meta = read_meta(log_dir)

    def keyed(k: int, name: str) -> Iterator[tuple[tuple[float, int], str, SensorReading]]:
        for reading in read_log(log_dir, name):
            yield (reading.stamp, k), name, reading

    merged = heapq.merge(*(keyed(k, n) for k, n in enumerate(meta["robots"])),
                         key=lambda item: item[0])
    for _, name, reading in merged:
        yield name, reading


def read_ground_truth(log_dir: str | Path) -> GroundTruth:
    """Rebuild the ground truth (world rasters, trajectories, movers) of a log."""
    meta = read_meta(log_dir)
    path = Path(log_dir) / "ground_truth.npz"
    try:
        data = np.load(path)
    except FileNotFoundError as exc:
        raise LogError(f"{path}: missing") from exc
    w = meta["world"]
    world = World(width=w["width"], height=w["height"], segments=data["segments"],
                  indoor=[np.asarray(p) for p in w["indoor"]],
                  ramps=[Ramp(**r) for r in w["ramps"]],
                  rough=[RoughPatch(**r) for r in w["rough"]],
                  interference=[InterferenceZone(**z) for z in w["interference"]],
                  seed=meta["seed"], occupancy=data["occupancy"], elevation=data["elevation"],
                  vertical=data["vertical"], indoor_mask=data["indoor_mask"],
                  features=data["features"], resolution=w["resolution"],
                  terrain_resolution=w["terrain_resolution"])
    names = meta.get("all_robots", meta["robots"])    # robots not logged still moved
    trajectories = {name: Trajectory(data[f"traj_{name}_stamps"], data[f"traj_{name}_poses"])
                    for name in names}
    movers = [Mover(name=m["name"], path=tuple(tuple(p) for p in m["path"]), speed=m["speed"],
                    length=m["length"], width=m["width"], start_delay=m["start_delay"])
              for m in meta["movers"]]
    return GroundTruth(world=world, datum=tuple(meta["datum"]), trajectories=trajectories,
                       movers=movers, seen=data["seen"])
