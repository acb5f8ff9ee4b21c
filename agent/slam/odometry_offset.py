"""Odometry on another clock: the offset between a robot's odometry stamps and its laser's,
found from the scans themselves, and the odometry re-stamped by it before the front-end.

A robot whose odometry is stamped late against its laser (unsynchronised clocks, a driver's
latency) gives every scan a prediction from where the robot was a moment before. In fast turns
that is degrees off, outside ICP's basin, and the front-end's corrections, the only other
source of headings, are then truncated by the same lag (docs/replay.md, "Odometry on another
clock"). So the offset is estimated from a heading the prediction cannot touch: the turn
between consecutive scans from the laser alone (:class:`ScanTurn`, the circular
cross-correlation of the scans' histograms of wall directions), compared with the turn
the odometry shows between the two scans' stamps shifted by each candidate offset
(:class:`OdometryOffsetEstimator`). :class:`OdometryRestamper` moves each odometry reading's
stamp by the offset found, holding scans back as long as the odometry before them may still
arrive. Pure computation, no I/O.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
from collections import deque
from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from agent.geometry import wrap_angle
from agent.sensors import LaserScan, Odometry, SensorReading
from agent.slam.options import OdometryOffsetOptions


class ScanTurn:
    """The heading change between consecutive scans of one laser, from the scans alone."""

    def __init__(self, options: OdometryOffsetOptions) -> None:
        self.options = options
        self._sin_bend = math.sin(math.radians(options.max_bend_deg))
        self._bins = int(options.histogram_bins)
        if self._bins < 36:
            raise ValueError(f"ScanTurn: histogram_bins must be >= 36, got {self._bins}")
        width = 2 * math.pi / self._bins
        reach = int(math.ceil(math.radians(options.max_turn_deg) / width))
        self._shifts = np.concatenate([np.arange(0, reach + 1), np.arange(-reach, 0)])
        self._width = width
        # the (1, 2, 1) / 4 kernel over neighbouring bins, applied circularly as a spectrum
        self._smooth = 0.5 + 0.5 * np.cos(2 * np.pi * np.arange(self._bins // 2 + 1)
                                          / self._bins)
        self._previous: NDArray[np.complex128] | None = None

    def turn(self, scan: LaserScan) -> float | None:
        """Radians the robot turned since the previous scan (counter-clockwise positive), or
        None for the first scan and wherever either scan has too few points on walls."""
        spectrum = self._spectrum(scan)
        previous, self._previous = self._previous, spectrum
        if spectrum is None or previous is None:
            return None
        corr = np.fft.irfft(spectrum * np.conj(previous), n=self._bins)
        idx = self._shifts % self._bins
        k = int(np.argmax(corr[idx]))
        best = int(idx[k])
        y0, y1, y2 = corr[(best - 1) % self._bins], corr[best], corr[(best + 1) % self._bins]
        den = y0 - 2.0 * y1 + y2
        sub = 0.5 * (y0 - y2) / den if den < 0 else 0.0  # a peak: refine it within one bin
        # walls fixed in the world turn the other way in the robot's frame
        return -float(self._shifts[k] + sub) * self._width

    def _spectrum(self, scan: LaserScan) -> NDArray[np.complex128] | None:
        """Spectrum of the histogram of wall directions: at each return whose neighbours in
        beam order are near and in line with it, the direction from the one before to the one
        after (robot frame)."""
        o = self.options
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        keep = scan.valid_mask() & (ranges <= o.max_range)
        if int(keep.sum()) < o.min_line_points:
            return None
        angles = scan.angles[keep] + scan.sensor_pose[2]
        r = ranges[keep]
        pts = np.stack([r * np.cos(angles), r * np.sin(angles)], axis=-1)
        before, after = pts[1:-1] - pts[:-2], pts[2:] - pts[1:-1]
        len_b, len_a = np.hypot(*before.T), np.hypot(*after.T)
        cross = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
        line = ((len_b < o.neighbour_gap_m) & (len_a < o.neighbour_gap_m)
                & (np.abs(cross) <= self._sin_bend * len_b * len_a) & (len_b > 0) & (len_a > 0))
        if int(line.sum()) < o.min_line_points:
            return None
        along = before[line] + after[line]
        direction = np.arctan2(along[:, 1], along[:, 0]) % (2 * math.pi)
        counts = np.bincount((direction / self._width).astype(np.int64) % self._bins,
                             minlength=self._bins).astype(np.float64)
        return np.fft.rfft(counts) * self._smooth


class OdometryOffsetEstimator:
    """Chooses the odometry's offset: the candidate under which the odometry's turns between
    scan stamps agree best with the laser's own, once it agrees clearly better than the
    offset in use (see the module docstring)."""

    def __init__(self, options: OdometryOffsetOptions) -> None:
        o = self.options = options
        if not (o.step_s > 0 and o.max_offset_s >= 0 and 0 < o.decisive_ratio <= 1):
            raise ValueError(f"OdometryOffsetEstimator: bad options {o}")
        n = int(round(o.max_offset_s / o.step_s))
        self.candidates = np.arange(-n, n + 1) * o.step_s
        self._scans: deque[tuple[float, float]] = deque(maxlen=o.window_scans)
        # bounded even where scans stop and odometry goes on (a dead laser)
        self._odom_t: deque[float] = deque(maxlen=20 * o.window_scans)
        self._odom_h: deque[float] = deque(maxlen=20 * o.window_scans)
        self._since = 0
        self.scores: NDArray[np.float64] | None = None  # the last evaluation, per candidate

    def add_odometry(self, stamp: float, heading: float) -> None:
        """One odometry reading, in stamp order (its heading unwrapped here); a non-finite
        one is left out (the front-end reports it)."""
        if not (math.isfinite(stamp) and math.isfinite(heading)):
            return
        if self._odom_h:
            last = self._odom_h[-1]
            heading = last + (heading - last + math.pi) % (2 * math.pi) - math.pi
        self._odom_t.append(float(stamp))
        self._odom_h.append(float(heading))

    def add_scan(self, stamp: float, turn: float | None) -> None:
        """One scan's stamp and its turn since the previous scan (None: not measured)."""
        self._scans.append((float(stamp), math.nan if turn is None else float(turn)))
        self._since += 1
        oldest = self._scans[0][0] - self.options.max_offset_s - 1.0
        while len(self._odom_t) > 2 and self._odom_t[1] < oldest:
            self._odom_t.popleft()
            self._odom_h.popleft()

    def due(self) -> bool:
        return self._since >= self.options.every_scans

    def estimate(self, current: float) -> float | None:
        """A new offset (s) where one fits clearly better than ``current``, else None."""
        o = self.options
        self._since = 0
        if len(self._scans) < 2 or len(self._odom_t) < 2:
            return None
        scans = np.array(self._scans)
        stamps, turns = scans[:, 0], scans[:, 1]
        ot, oh = np.array(self._odom_t), np.array(self._odom_h)
        span = o.max_offset_s
        pair = (np.isfinite(turns[1:]) & (stamps[:-1] - span >= ot[0])
                & (stamps[1:] + span <= ot[-1]))
        if int(pair.sum()) < o.min_scans:
            return None
        t0, t1 = stamps[:-1][pair], stamps[1:][pair]
        laser = turns[1:][pair]
        c = self.candidates[:, None]
        odo = np.interp(t1 + c, ot, oh) - np.interp(t0 + c, ot, oh)
        clip = math.radians(o.residual_clip_deg)
        self.scores = np.minimum(np.abs(wrap_angle(laser - odo)), clip).mean(axis=1)
        best = int(np.argmin(self.scores))
        now = int(np.argmin(np.abs(self.candidates - current)))
        if best == now or self.scores[best] > o.decisive_ratio * self.scores[now]:
            return None
        return float(self.candidates[best])


class OdometryRestamper:
    """One robot's readings with each odometry stamp moved by the estimated offset, in (new)
    stamp order; everything but odometry keeps its stamp. ``restamp`` for a log, ``push``
    and ``flush`` for a live source: the same readings in the same order."""

    def __init__(self, options: OdometryOffsetOptions | None = None) -> None:
        self.options = options or OdometryOffsetOptions()
        self.turns = ScanTurn(self.options)
        self.estimator = OdometryOffsetEstimator(self.options)
        self.offset = 0.0
        """Seconds the odometry's stamps run late against the laser's (subtracted)."""
        self.changes: list[tuple[float, float]] = []
        """(scan stamp, new offset) for each change, for a report."""
        self.dropped = 0
        """Odometry readings left out because a change moved them behind what was already
        passed on (once per change, at most the change's length of odometry)."""
        self._held: list[tuple[float, int, int, SensorReading]] = []
        self._order = itertools.count()
        self._passed = -math.inf

    def restamp(self, readings: Iterable[SensorReading]) -> Iterator[SensorReading]:
        """Re-stamp ``readings`` (stamp order) lazily; a scan is passed on once no odometry
        reading still to come can be older than it."""
        for r in readings:
            yield from self.push(r)
        yield from self.flush()

    def push(self, r: SensorReading) -> list[SensorReading]:
        """One reading in (stamp order), the readings now due out (for a live source; a scan
        is held while odometry stamped before it may still arrive, at most the offset)."""
        raw = float(r.stamp)
        if not math.isfinite(raw):  # passed on where it is, for the front-end to report
            return [r]
        if isinstance(r, Odometry):
            self.estimator.add_odometry(raw, float(r.pose[2]))
            if self.offset:
                r = dataclasses.replace(r, stamp=raw - self.offset)
            if r.stamp < self._passed:
                self.dropped += 1
                return []
            if not self._held and not self.offset:
                self._passed = raw
                return [r]
            heapq.heappush(self._held, (float(r.stamp), 0, next(self._order), r))
        else:
            if isinstance(r, LaserScan):
                self._on_scan(r)
            if not self._held and not self.offset:  # nothing to reorder: straight through
                self._passed = raw
                return [r]
            # odometry first among equal stamps, as a log writes a laser line's own pose
            heapq.heappush(self._held, (raw, 1, next(self._order), r))
        limit = raw - max(self.offset, 0.0)
        out = []
        while self._held and self._held[0][0] <= limit:
            self._passed = self._held[0][0]
            out.append(heapq.heappop(self._held)[3])
        return out

    def flush(self) -> list[SensorReading]:
        """The readings still held, in order (the source ended)."""
        out = [heapq.heappop(self._held)[3] for _ in range(len(self._held))]
        if out:
            self._passed = max(self._passed, float(out[-1].stamp))
        return out

    def _on_scan(self, scan: LaserScan) -> None:
        self.estimator.add_scan(scan.stamp, self.turns.turn(scan))
        if self.estimator.due():
            new = self.estimator.estimate(self.offset)
            if new is not None:
                self.offset = new
                self.changes.append((float(scan.stamp), new))
