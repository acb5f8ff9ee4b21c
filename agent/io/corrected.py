"""Corrected CARMEN keyframe logs (``../shared/datasets/carmen_corrected/*.log.gz``).

Each file holds laser scans at keyframes (one every ~0.5-1 m or ~30 deg of motion) with the
pose a SLAM system corrected and its authors checked: ``FLASER n r_1..r_n x y theta x y theta
t host t`` with both poses the corrected laser pose. ``ODOM`` lines repeat corrected poses and
``NEFF`` lines (a particle filter's effective sample size) carry nothing for us; both are
counted and skipped, as are ``PARAM`` lines (kept) and ``#`` comments. There is no raw odometry:
:mod:`agent.io.odometry_noise` makes it from the corrected poses.

What the files hold, read rather than assumed (docs/replay.md, "Corrected logs"):

- the beam count (180, 181, 360 or 361) and so the geometry
  (:func:`agent.io.beams.flaser_geometry`);
- the no-return value: a maximum reading that repeats (e.g. 81.91 or 32.767) is the scanner's
  "nothing seen" and becomes ``range_max`` (readings at or beyond it are no return); a maximum
  that occurs once or twice is a real echo, and ``range_max`` is put just above it;
- the clock: some files stamp every scan 0 or print Unix stamps with six digits (all alike); the
  logged stamps are used only when they increase strictly, otherwise a nominal clock is made from
  the motion (``CorrectedOptions.speed_mps`` / ``turn_rps``) and ``clock`` says so.

A malformed line raises ValueError naming the file, the line and why; the input is bounded
(``max_bytes`` of decompressed text, ``max_beams`` per scan).
"""

from __future__ import annotations

import gzip
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.geometry import relative
from agent.io.beams import flaser_geometry
from agent.sensors import LaserScan, Odometry, SensorReading

SKIPPED = frozenset({"ODOM", "NEFF", "SYNC", "TRUEPOS"})


@dataclass(frozen=True)
class CorrectedOptions:
    max_bytes: int = 256 * 1024 * 1024
    """Decompressed text read at most (the largest shared file is ~20 MB)."""
    max_beams: int = 4096
    sentinel_fraction: float = 1e-4
    """A maximum reading shared by at least this fraction of all beams is the no-return value."""
    speed_mps: float = 0.5
    turn_rps: float = 0.5
    min_step_s: float = 0.2
    """The nominal clock (when the logged stamps do not increase): each keyframe follows the
    last after ``max(distance / speed_mps, turn / turn_rps, min_step_s)`` seconds."""


@dataclass(frozen=True)
class CorrectedLog:
    """One corrected log: scans, their corrected (reference) poses and what was read."""

    path: str
    name: str
    """File name without ``.log.gz`` (e.g. ``intel-corrected``)."""
    stamps: NDArray[np.float64]
    """(N,) strictly increasing scan stamps (logged or nominal, see ``clock``)."""
    poses: NDArray[np.float64]
    """(N, 3) corrected laser poses: the reference."""
    ranges: NDArray[np.float32]
    """(N, beams) ranges in metres."""
    angle_min: float
    angle_increment: float
    range_max: float
    clock: str
    """``"logged"`` or ``"nominal"``."""
    logged: NDArray[np.float64] | None = None
    """(N,) the stamps as the file holds them (whatever ``clock`` says)."""
    counts: dict[str, int] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)

    @property
    def beams(self) -> int:
        return int(self.ranges.shape[1])

    @property
    def data_s(self) -> float:
        return float(self.stamps[-1] - self.stamps[0]) if len(self.stamps) else 0.0

    def scan(self, k: int, ranges: NDArray[np.float32] | None = None) -> LaserScan:
        """Scan ``k`` as a reading (optionally with other ``ranges`` of the same shape)."""
        return LaserScan(stamp=float(self.stamps[k]),
                         ranges=self.ranges[k] if ranges is None else ranges,
                         angle_min=self.angle_min, angle_increment=self.angle_increment,
                         range_max=self.range_max)


def _open(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="latin-1")
    return open(path, encoding="latin-1")


def read_corrected(path: str | Path, options: CorrectedOptions | None = None) -> CorrectedLog:
    """Read a corrected keyframe log; raises ValueError (file, line, reason) on bad input,
    OSError if it cannot be read."""
    o = options or CorrectedOptions()
    path = Path(path)
    counts: dict[str, int] = {}
    params: dict[str, str] = {}
    stamps: list[float] = []
    poses: list[list[float]] = []
    ranges: list[NDArray[np.float64]] = []
    read = 0
    beams = None
    with _open(path) as f:
        for number, line in enumerate(f, start=1):
            read += len(line)
            if read > o.max_bytes:
                raise ValueError(f"{path}: more than {o.max_bytes} bytes of text")
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            kind = tok[0]
            counts[kind] = counts.get(kind, 0) + 1
            where = f"{path}:{number}"
            if kind == "PARAM":
                if len(tok) >= 3:
                    params[tok[1]] = tok[2]
                continue
            if kind in SKIPPED:
                continue
            if kind != "FLASER":
                raise ValueError(f"{where}: unknown message type {kind!r}")
            try:
                n = int(tok[1])
            except (IndexError, ValueError):
                raise ValueError(f"{where}: FLASER num_readings missing or not an integer"
                                 ) from None
            if not 2 <= n <= o.max_beams:
                raise ValueError(f"{where}: FLASER with {n} readings (2..{o.max_beams})")
            if beams is not None and n != beams:
                raise ValueError(f"{where}: FLASER with {n} readings after scans of {beams}")
            beams = n
            if len(tok) != 2 + n + 6 + 3:
                raise ValueError(f"{where}: FLASER with {n} readings needs {n + 11} fields, "
                                 f"got {len(tok)}")
            try:
                values = np.array(tok[2:2 + n + 6] + [tok[-3]], dtype=np.float64)
            except ValueError:
                raise ValueError(f"{where}: a FLASER field is not a number") from None
            if not np.isfinite(values).all():
                raise ValueError(f"{where}: non-finite value in FLASER")
            if (values[:n] < 0).any():
                raise ValueError(f"{where}: negative range in FLASER")
            ranges.append(values[:n])
            poses.append(values[n:n + 3].tolist())
            stamps.append(float(values[-1]))
    if not ranges:
        raise ValueError(f"{path}: no FLASER scans")
    r = np.array(ranges, dtype=np.float32)
    p = np.array(poses, dtype=np.float64)
    t = logged = np.array(stamps, dtype=np.float64)
    clock = "logged"
    if len(t) < 2 or not (np.diff(t) > 0).all():
        t, clock = nominal_clock(p, o), "nominal"
    angle_min, inc = flaser_geometry(int(beams))
    name = path.name.removesuffix(".gz").removesuffix(".log")
    return CorrectedLog(path=str(path), name=name, stamps=t, poses=p, ranges=r,
                        angle_min=angle_min, angle_increment=inc,
                        range_max=no_return_range(r, o.sentinel_fraction), clock=clock,
                        logged=logged, counts=counts, params=params)


def no_return_range(ranges: NDArray, sentinel_fraction: float = 1e-4) -> float:
    """The ``range_max`` of a scanner from its readings: the maximum reading if it repeats
    (at least ``sentinel_fraction`` of all beams; the "no return" value), else just above it."""
    top = float(ranges.max())
    at_top = int(np.count_nonzero(ranges >= np.float32(top)))
    if at_top >= max(3, sentinel_fraction * ranges.size):
        return top
    return float(np.nextafter(np.float32(top), np.float32(np.inf)))


def nominal_clock(poses: NDArray, options: CorrectedOptions | None = None
                  ) -> NDArray[np.float64]:
    """Stamps from the motion between keyframes (see ``CorrectedOptions``), starting at 0."""
    o = options or CorrectedOptions()
    if len(poses) < 2:
        return np.zeros(len(poses))
    d = relative(poses[:-1], poses[1:])
    step = np.maximum.reduce([np.hypot(d[:, 0], d[:, 1]) / o.speed_mps,
                              np.abs(d[:, 2]) / o.turn_rps,
                              np.full(len(d), o.min_step_s)])
    return np.concatenate([[0.0], np.cumsum(step)])


def clock_offset(log_stamps: NDArray, keyframe_stamps: NDArray, tolerance: float = 0.02,
                 tries: int = 500) -> tuple[float, NDArray[np.int64]]:
    """Where the keyframes of a corrected log sit in the raw log they were made from: the
    offset ``o`` such that most ``keyframe_stamps + o`` are a stamp of ``log_stamps`` (sorted)
    within ``tolerance`` s (ACES' corrected log counts from the raw log's first message;
    Intel's prints six digits, so 10 ms apart; the raw scans are 0.2 s apart), and
    for each keyframe the index of its raw scan, or -1. Tries the offsets that put the first
    keyframe on one of the first ``tries`` raw scans."""
    raw = np.asarray(log_stamps, dtype=np.float64)
    key = np.asarray(keyframe_stamps, dtype=np.float64)
    best, best_n = 0.0, -1
    for off in raw[:tries] - key[0]:
        n = int((_nearest(raw, key + off)[1] <= tolerance).sum())
        if n > best_n:
            best, best_n = float(off), n
    idx, d = _nearest(raw, key + best)
    return best, np.where(d <= tolerance, idx, -1)


def _nearest(sorted_stamps: NDArray, q: NDArray) -> tuple[NDArray[np.int64], NDArray]:
    i = np.clip(np.searchsorted(sorted_stamps, q), 1, len(sorted_stamps) - 1)
    lo = i - 1
    pick = np.where(np.abs(sorted_stamps[lo] - q) <= np.abs(sorted_stamps[i] - q), lo, i)
    return pick, np.abs(sorted_stamps[pick] - q)


def corrected_readings(log: CorrectedLog, odometry: NDArray) -> list[SensorReading]:
    """The replay input: at each keyframe an :class:`Odometry` reading with ``odometry[k]``
    (N, 3; see :func:`agent.io.odometry_noise.noisy_odometry`), then its scan, both at the
    scan's stamp (as the CARMEN reader emits a FLASER's odometry pose)."""
    odometry = np.asarray(odometry, dtype=np.float64)
    if odometry.shape != (len(log.stamps), 3):
        raise ValueError(f"corrected_readings: odometry of shape {odometry.shape} for "
                         f"{len(log.stamps)} scans")
    out: list[SensorReading] = []
    for k, pose in enumerate(odometry.tolist()):
        out.append(Odometry(stamp=float(log.stamps[k]), pose=tuple(pose)))
        out.append(log.scan(k))
    return out
