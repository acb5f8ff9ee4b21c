"""CARMEN laser logs (``.clf``, ``.clf.gz``): FLASER, RLASER, ROBOTLASER1/2, RAWLASER1-4, ODOM,
PARAM.

Every message ends with ``ipc_timestamp ipc_hostname logger_timestamp``; readings are stamped with
the ipc timestamp, which is what the Kümmerle relations files refer to. Logs are not strictly in
stamp order (the Intel log has ODOM lines up to 0.9 s late), so readings pass through a reorder
buffer of ``reorder_window`` seconds and come out in stamp order.

FLASER/RLASER carry the laser pose and the odometry pose of the robot at the scan; the odometry
pose becomes an :class:`Odometry` reading with the scan's stamp (emitted just before the scan),
and the laser's offset from the robot (``relative(odometry, laser)``) becomes the scan's
``sensor_pose``. FLASER/RLASER lines do not say their beam geometry; it follows from the beam count
(``agent.io.beams.flaser_geometry``, shared with the corrected logs' reader): 181 or 361 beams
span -90..+90 deg, 180 or 360 beams step 180/N deg from -90 deg (CARMEN's own guess for a SICK).
ROBOTLASER and RAWLASER lines carry their own start angle and resolution, used as written.

No-return readings: a beam at or beyond the scanner's maximum range, and a beam holding one of
the SICK LMS error codes (the top ten values of its 13-bit cm or 15-bit mm range word, e.g.
81.91 or 32.767 m: "no echo", "dazzled", ...), are written as ``inf``, which the front-end treats
as missing data; zero readings stay zero (too close / invalid) and are ignored.

A malformed line is recorded in the :class:`CarmenReport` with its line number and reason, and
reading goes on; nothing is silently dropped.
"""

from __future__ import annotations

import gzip
import heapq
import io
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.io.beams import flaser_geometry
from agent.sensors import LaserScan, Odometry, SensorReading

log = logging.getLogger(__name__)

IGNORED = frozenset({"SYNC", "TRUEPOS", "NMEA-GGA", "NMEA-RMC", "GPS-GGA", "GPS-RMC", "SONAR",
                     "BUMPER", "SCANMARK", "POSITIONLASER", "VECTORMOVE", "ROBOTVELOCITY",
                     "IMU", "FLASER3D", "RAWLASER3D", "NEFF"})
"""Message types this reader knows and deliberately skips (counted, not errors)."""


@dataclass(frozen=True)
class LineError:
    line: int
    reason: str
    text: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.reason}: {self.text[:80]!r}"


@dataclass
class CarmenReport:
    """What reading a log found: message counts, PARAM values and every malformed line."""

    path: str = ""
    counts: dict[str, int] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    errors: list[LineError] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """Things worth knowing that are not errors (e.g. how laser mounts were derived)."""
    lines: int = 0

    @property
    def ok(self) -> bool:
        return not self.errors

    def summary(self) -> str:
        msgs = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        return (f"{self.path}: {self.lines} lines, {msgs}; {len(self.errors)} malformed"
                + "".join(f"\n  {e}" for e in self.errors[:20])
                + "".join(f"\n  note: {n}" for n in self.notes))


class _Malformed(ValueError):
    pass


_SICK_ERROR_BANDS = ((81.81, 81.915), (32.757, 32.7675))
"""Ranges (m) that a SICK LMS writes instead of a distance: the top ten codes of its range word
(8181-8191 cm in cm mode, 32757-32767 mm in the 32 m mm mode) mean no echo, dazzling and the
like. The 8 m and 16 m mm modes' codes (8.181-8.191, 16.373-16.383 m) are left alone: in a cm-mode
log those are real distances."""


def no_returns_as_inf(ranges: np.ndarray, range_max: float) -> np.ndarray:
    """float32 ranges with every no-return reading (at or beyond ``range_max``, or a SICK error
    code, see ``_SICK_ERROR_BANDS``) replaced by ``inf``."""
    r = ranges.astype(np.float32)
    bad = r >= range_max
    for lo, hi in _SICK_ERROR_BANDS:
        bad |= (r >= lo) & (r <= hi)
    r[bad] = np.inf
    return r


def _offset(robot: np.ndarray, laser: np.ndarray) -> tuple[float, float, float]:
    """The laser's pose in the robot frame, ``relative(robot, laser)``; scalar maths because
    this runs once per line and NumPy's per-call overhead would dominate."""
    x, y, t = (float(v) for v in robot)
    lx, ly, lt = (float(v) for v in laser)
    c, s = math.cos(t), math.sin(t)
    dx, dy = lx - x, ly - y
    dt = math.remainder(lt - t, 2 * math.pi)
    return (c * dx + s * dy, -s * dx + c * dy, math.pi if dt == -math.pi else dt)


def _numbers(tokens: list[str]) -> tuple[np.ndarray, float]:
    """All numeric fields of a message (between the type and ``ipc_hostname``) and the ipc
    timestamp, converted in one NumPy call; on failure name the first offending field."""
    if len(tokens) < 4:
        raise _Malformed(f"{tokens[0]}: too few fields ({len(tokens)})")
    try:
        values = np.array(tokens[1:-2], dtype=np.float64)
        float(tokens[-1])
    except ValueError:
        for k, t in enumerate([*tokens[1:-2], tokens[-1]]):
            try:
                float(t)
            except ValueError:
                field_no = k + 1 if k < len(tokens) - 3 else len(tokens) - 1
                raise _Malformed(f"{tokens[0]}: field {field_no} ({t!r}) is not a number "
                                 "(or the line has the wrong number of fields)") from None
        raise
    if not np.isfinite(values).all():
        raise _Malformed(f"{tokens[0]}: non-finite value in field "
                         f"{int(np.flatnonzero(~np.isfinite(values))[0]) + 1}")
    return values[:-1], float(values[-1])


def _count(values: np.ndarray, at: int, what: str) -> int:
    if at >= len(values):
        raise _Malformed(f"{what} missing")
    v = values[at]
    if v != int(v) or not 0 <= v <= 100_000:
        raise _Malformed(f"{what}: {v} is not a plausible count")
    return int(v)


def _need(values: np.ndarray, count: int, what: str) -> None:
    if len(values) != count:
        raise _Malformed(f"{what}: expected {count} numeric fields before ipc_hostname, "
                         f"got {len(values)}")


@dataclass(frozen=True)
class CarmenOptions:
    range_max: float = 50.0
    """Default maximum range (m) of FLASER/RLASER scanners; readings at or beyond it mean no
    return (Intel's 81.83 and Aces' 50.00 both do). PARAM robot_front_laser_max overrides it."""
    reorder_window: float = 5.0


class _Parser:
    """One method per message type; each returns the readings of one line or raises
    _Malformed with the reason."""

    def __init__(self, options: CarmenOptions, report: CarmenReport) -> None:
        self.o = options
        self.report = report

    def flaser(self, tokens: list[str]) -> list[SensorReading]:
        # FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp host logger
        v, stamp = _numbers(tokens)
        return self.flaser_values(tokens[0], v, stamp)

    def flaser_values(self, what: str, v: np.ndarray, stamp: float) -> list[SensorReading]:
        rear = what == "RLASER"
        n = _count(v, 0, f"{what} num_readings")
        _need(v, 1 + n + 6, f"{what} with {n} readings")
        poses = v[1 + n:]
        key = "robot_rear_laser_max" if rear else "robot_front_laser_max"
        range_max = float(self.report.params.get(key, self.o.range_max))
        mount = self.mount(what, poses[3:], poses[:3])
        # Beams span 180 deg about the laser's heading; a rear laser whose logged pose was not
        # turned round still looks backwards.
        backwards = rear and abs(mount[2]) < np.pi / 2
        angle_min, inc = flaser_geometry(max(n, 2))
        scan = LaserScan(stamp=stamp, ranges=no_returns_as_inf(v[1:1 + n], range_max),
                         angle_min=angle_min + np.pi if backwards else angle_min,
                         angle_increment=inc, range_max=range_max, sensor_pose=mount)
        return [Odometry(stamp=stamp, pose=tuple(poses[3:].tolist())), scan]

    def mount(self, what: str, odom: np.ndarray, laser: np.ndarray
              ) -> tuple[float, float, float]:
        """The laser's pose on the robot, ``relative(odometry pose, laser pose)``. Some loggers
        write a corrected (localised) laser pose beside raw odometry; then that difference is
        drift, not a mount. An offset over 1 m falls back to PARAM robot_frontlaser_offset (or
        robot_rearlaser_offset), noted once in the report."""
        offset = _offset(odom, laser)
        if np.hypot(offset[0], offset[1]) <= 1.0:
            return offset
        key = "robot_rearlaser_offset" if what == "RLASER" else "robot_frontlaser_offset"
        note = (f"{what}: laser pose is not a fixed mount on the odometry pose (offset "
                f"{np.hypot(offset[0], offset[1]):.1f} m); using PARAM {key}")
        if note.split(" (")[0] not in {n.split(" (")[0] for n in self.report.notes}:
            self.report.notes.append(note)
        try:
            x = float(self.report.params.get(key, 0.0))
        except ValueError:
            x = 0.0
        return (x, 0.0, np.pi if what == "RLASER" else 0.0)

    def odom(self, tokens: list[str]) -> list[SensorReading]:
        # ODOM x y theta tv rv accel ipc_timestamp host logger
        v, stamp = _numbers(tokens)
        return self.odom_values("ODOM", v, stamp)

    def odom_values(self, what: str, v: np.ndarray, stamp: float) -> list[SensorReading]:
        _need(v, 6, "ODOM (x y theta tv rv accel)")
        return [Odometry(stamp=stamp, pose=tuple(v[:3].tolist()))]

    def _laser_body(self, tokens: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Header, ranges and what follows the remissions, for ROBOTLASER and RAWLASER:
        ``type start_angle fov resolution max_range accuracy remission_mode n r.. m rem..``."""
        what = tokens[0]
        v, stamp = _numbers(tokens)
        if len(v) < 8:
            raise _Malformed(f"{what}: header incomplete")
        n = _count(v, 7, f"{what} num_readings")
        m = _count(v, 8 + n, f"{what} num_remissions")
        if not (0.0 < v[3] < math.pi / 8 and v[4] > 0.0):
            raise _Malformed(f"{what}: implausible header (resolution {v[3]} rad, "
                             f"max_range {v[4]} m)")
        return v[:7], v[8:8 + n], v[9 + n + m:], stamp

    def robotlaser(self, tokens: list[str]) -> list[SensorReading]:
        # ... laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv fwd side turn_axis
        what = tokens[0]
        head, ranges, rest, stamp = self._laser_body(tokens)
        _need(rest, 11, f"{what} after the remissions")
        scan = LaserScan(stamp=stamp, ranges=no_returns_as_inf(ranges, head[4]),
                         angle_min=head[1], angle_increment=head[3], range_max=head[4],
                         sensor_pose=self.mount(what, rest[3:6], rest[:3]))
        return [Odometry(stamp=stamp, pose=tuple(rest[3:6].tolist())), scan]

    def rawlaser(self, tokens: list[str]) -> list[SensorReading]:
        what = tokens[0]
        head, ranges, rest, stamp = self._laser_body(tokens)
        _need(rest, 0, f"{what} after the remissions")
        return [LaserScan(stamp=stamp, ranges=no_returns_as_inf(ranges, head[4]),
                          angle_min=head[1], angle_increment=head[3], range_max=head[4])]

    def param(self, tokens: list[str]) -> list[SensorReading]:
        if len(tokens) < 3:
            raise _Malformed("PARAM: expected name and value")
        self.report.params[tokens[1]] = tokens[2]
        return []

    _FAST = {"FLASER": "flaser_values", "RLASER": "flaser_values", "ODOM": "odom_values"}

    def block(self, tokens: list[list[str]]) -> list[list[SensorReading] | _Malformed]:
        """Parse many lines: the frequent messages are grouped by type and field count and
        converted with one NumPy call per group (per-line conversion would dominate on real
        logs); anything the fast path cannot take goes through :meth:`tokens` one by one."""
        results: list[list[SensorReading] | _Malformed | None] = [None] * len(tokens)
        groups: dict[tuple[str, int], list[int]] = {}
        for i, tok in enumerate(tokens):
            if tok[0] in self._FAST and len(tok) >= 4:
                groups.setdefault((tok[0], len(tok)), []).append(i)
        for (kind, _), idx in groups.items():
            try:
                arr = np.array([tokens[i][1:-2] + tokens[i][-1:] for i in idx], dtype=np.float64)
            except ValueError:
                continue                       # some line is bad: the slow path names it
            finite = np.isfinite(arr).all(axis=1)
            convert = getattr(self, self._FAST[kind])
            for row, ok, i in zip(arr, finite, idx, strict=True):
                if ok:
                    try:
                        results[i] = convert(kind, row[:-2], float(row[-2]))
                    except _Malformed as exc:
                        results[i] = exc
        for i, r in enumerate(results):
            if r is None:
                try:
                    results[i] = self.tokens(tokens[i])
                except _Malformed as exc:
                    results[i] = exc
        return results

    def line(self, text: str) -> list[SensorReading]:
        return self.tokens(text.split())

    def tokens(self, tokens: list[str]) -> list[SensorReading]:
        kind = tokens[0]
        if kind in ("FLASER", "RLASER"):
            return self.flaser(tokens)
        if kind == "ODOM":
            return self.odom(tokens)
        if kind in ("ROBOTLASER1", "ROBOTLASER2"):
            return self.robotlaser(tokens)
        if kind.startswith("RAWLASER") and kind[8:].isdigit():
            return self.rawlaser(tokens)
        if kind == "PARAM":
            return self.param(tokens)
        if kind in IGNORED:
            self.report.ignored[kind] = self.report.ignored.get(kind, 0) + 1
            return []
        raise _Malformed(f"unknown message type {kind!r}")


def _open(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="latin-1")
    return open(path, encoding="latin-1")


def _blocks(f, report: CarmenReport, size: int = 2048
            ) -> Iterator[tuple[list[int], list[list[str]]]]:
    """Line numbers and tokens of the non-comment lines, ``size`` lines at a time; a block also
    ends after each PARAM line, so a parameter applies to exactly the lines after it."""
    numbers: list[int] = []
    tokens: list[list[str]] = []
    for number, raw in enumerate(f, start=1):
        report.lines = number
        tok = raw.split()
        if not tok or tok[0].startswith("#"):
            continue
        numbers.append(number)
        tokens.append(tok)
        if len(tokens) >= size or tok[0] == "PARAM":
            yield numbers, tokens
            numbers, tokens = [], []
    if tokens:
        yield numbers, tokens


def read_carmen(path: str | Path, report: CarmenReport | None = None,
                options: CarmenOptions | None = None) -> Iterator[SensorReading]:
    """Yield the LaserScan and Odometry readings of a CARMEN log in stamp order.

    Pass a :class:`CarmenReport` to collect counts, PARAM values and malformed lines (each with
    its line number and reason). A reading later than ``reorder_window`` behind one already
    yielded cannot be put in order; it is reported as a line error instead of being reordered.
    """
    path = Path(path)
    report = report if report is not None else CarmenReport()
    report.path = str(path)
    options = options or CarmenOptions()
    parser = _Parser(options, report)
    heap: list[tuple[float, int, int, SensorReading]] = []
    seq = 0
    last_out = -math.inf
    newest = -math.inf
    with _open(path) as f:
        for numbers, tokens in _blocks(f, report):
            for number, tok, result in zip(numbers, tokens, parser.block(tokens), strict=True):
                if isinstance(result, _Malformed):
                    report.errors.append(LineError(number, str(result), " ".join(tok)))
                    continue
                report.counts[tok[0]] = report.counts.get(tok[0], 0) + 1
                for r in result:
                    if r.stamp < last_out:
                        report.errors.append(LineError(
                            number, f"stamp {r.stamp:.6f} is {last_out - r.stamp:.3f} s older "
                            f"than a reading already emitted (reorder window "
                            f"{options.reorder_window} s)", " ".join(tok)))
                        continue
                    heapq.heappush(heap, (r.stamp, number, seq, r))
                    seq += 1
                    newest = max(newest, r.stamp)
                while heap and heap[0][0] < newest - options.reorder_window:
                    stamp, *_, r = heapq.heappop(heap)
                    last_out = stamp
                    yield r
    while heap:
        stamp, *_, r = heapq.heappop(heap)
        yield r
    if report.errors:
        log.warning("%s", report.summary())


def read_carmen_arrays(path: str | Path, report: CarmenReport | None = None,
                       options: CarmenOptions | None = None) -> dict[str, np.ndarray]:
    """The laser stamps and the odometry pose at each scan, as arrays (for metrics): keys
    ``scan_stamps`` (N,), ``scan_odometry`` (N, 3)."""
    stamps, odo = [], []
    last: Odometry | None = None
    for r in read_carmen(path, report, options):
        if isinstance(r, Odometry):
            last = r
        elif isinstance(r, LaserScan):
            stamps.append(r.stamp)
            odo.append(last.pose if last is not None and last.stamp == r.stamp
                       else (np.nan, np.nan, np.nan))
    return {"scan_stamps": np.asarray(stamps), "scan_odometry": np.asarray(odo).reshape(-1, 3)}
