"""Degraded variants of a log's readings, made on the fly (nothing is written): what a worse
robot would have recorded in the same run. Each takes readings in stamp order and returns new
ones in stamp order; the random ones are seeded (same seed, same output).

- ``drop_half``: every second laser scan dropped (a slower scanner; odometry kept).
- ``outliers``: 5 % of each scan's beams replaced by a spurious return, uniform in 0.1-20 m
  (dust, people, glass; the beams are drawn anew per scan).
- ``time_offset``: odometry stamped 0.1 s late against the laser (unsynchronised clocks): each
  odometry pose carries the stamp of 0.1 s after it was measured.
- ``fov120``: only the beams within +-60 deg of the laser's heading (a 120 deg scanner).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from agent.sensors import LaserScan, Odometry, SensorReading


@dataclass(frozen=True)
class DegradeOptions:
    keep_every: int = 2
    outlier_fraction: float = 0.05
    outlier_min_m: float = 0.1
    outlier_max_m: float = 20.0
    odometry_delay_s: float = 0.1
    fov_deg: float = 120.0


def drop_half(readings: Iterable[SensorReading], o: DegradeOptions, seed: int = 0
              ) -> list[SensorReading]:
    """Keep scan 0, ``keep_every``, ``2 keep_every``, ...; every other reading unchanged."""
    out, k = [], 0
    for r in readings:
        if isinstance(r, LaserScan):
            k += 1
            if (k - 1) % o.keep_every:
                continue
        out.append(r)
    return out


def outliers(readings: Iterable[SensorReading], o: DegradeOptions, seed: int = 0
             ) -> list[SensorReading]:
    """Replace ``round(outlier_fraction * beams)`` beams of each scan by uniform ranges."""
    rng = np.random.default_rng(seed)
    out = []
    for r in readings:
        if isinstance(r, LaserScan) and len(r.ranges):
            n = len(r.ranges)
            m = int(round(o.outlier_fraction * n))
            ranges = r.ranges.copy()
            idx = rng.choice(n, size=m, replace=False)
            ranges[idx] = rng.uniform(o.outlier_min_m, o.outlier_max_m, size=m)
            r = dataclasses.replace(r, ranges=ranges)
        out.append(r)
    return out


def time_offset(readings: Iterable[SensorReading], o: DegradeOptions, seed: int = 0
                ) -> list[SensorReading]:
    """Every odometry reading's stamp moved ``odometry_delay_s`` later; re-sorted (stable)."""
    shifted = [dataclasses.replace(r, stamp=r.stamp + o.odometry_delay_s)
               if isinstance(r, Odometry) else r for r in readings]
    return sorted(shifted, key=lambda r: r.stamp)


def fov_cut(readings: Iterable[SensorReading], o: DegradeOptions, seed: int = 0
            ) -> list[SensorReading]:
    """Each scan cut to the beams within ``fov_deg / 2`` of the laser's heading."""
    if not 0 < o.fov_deg <= 360:
        raise ValueError(f"fov_cut: fov_deg must be in (0, 360], got {o.fov_deg}")
    half = np.radians(o.fov_deg) / 2
    out = []
    for r in readings:
        if isinstance(r, LaserScan):
            keep = np.flatnonzero(np.abs(r.angles) <= half + 1e-9)
            if len(keep) == 0:
                raise ValueError(f"fov_cut: scan at {r.stamp} has no beam within "
                                 f"+-{o.fov_deg / 2} deg")
            r = dataclasses.replace(
                r, ranges=r.ranges[keep[0]:keep[-1] + 1].copy(),
                angle_min=float(r.angle_min + keep[0] * r.angle_increment))
        out.append(r)
    return out


DEGRADATIONS: dict[str, Callable[..., list[SensorReading]]] = {
    "drop_half": drop_half, "outliers": outliers, "time_offset": time_offset,
    "fov120": fov_cut,
}


def degrade(readings: Iterable[SensorReading], name: str, seed: int = 0,
            options: DegradeOptions | None = None) -> list[SensorReading]:
    """Apply the degradation ``name`` (one of :data:`DEGRADATIONS`); ValueError otherwise."""
    try:
        fn = DEGRADATIONS[name]
    except KeyError:
        raise ValueError(f"unknown degradation {name!r}; have: {', '.join(DEGRADATIONS)}"
                         ) from None
    return fn(readings, options or DegradeOptions(), seed)
