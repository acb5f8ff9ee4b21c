"""WGS84 latitude/longitude to UTM easting/northing (transverse Mercator, Snyder's series, mm
accuracy within a zone), for sensor_msgs/NavSatFix. Vectorised; no I/O."""

from __future__ import annotations

import numpy as np

A = 6378137.0
F = 1 / 298.257223563
K0 = 0.9996
E2 = F * (2 - F)
EP2 = E2 / (1 - E2)


def zone_of(lon_deg: float) -> int:
    return int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1


def to_utm(lat_deg, lon_deg, zone: int | None = None):
    """``(easting, northing, zone)``; the southern hemisphere gets the 10,000 km false
    northing. ``zone`` forces a zone (a fleet datum's), else the longitude's own."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.asarray(lon_deg, dtype=np.float64)
    if np.any(np.abs(np.degrees(lat)) > 84.0):
        raise ValueError("UTM covers latitudes -80..84 degrees")
    z = zone if zone is not None else zone_of(float(np.ravel(lon)[0]))
    lon0 = np.radians(-183.0 + 6.0 * z)
    dl = np.radians(lon) - lon0
    n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    t = np.tan(lat) ** 2
    c = EP2 * np.cos(lat) ** 2
    a = np.cos(lat) * dl
    m = A * ((1 - E2 / 4 - 3 * E2**2 / 64 - 5 * E2**3 / 256) * lat
             - (3 * E2 / 8 + 3 * E2**2 / 32 + 45 * E2**3 / 1024) * np.sin(2 * lat)
             + (15 * E2**2 / 256 + 45 * E2**3 / 1024) * np.sin(4 * lat)
             - (35 * E2**3 / 3072) * np.sin(6 * lat))
    east = K0 * n * (a + (1 - t + c) * a**3 / 6
                     + (5 - 18 * t + t**2 + 72 * c - 58 * EP2) * a**5 / 120) + 500000.0
    north = K0 * (m + n * np.tan(lat) * (a**2 / 2 + (5 - t + 9 * c + 4 * c**2) * a**4 / 24
                                         + (61 - 58 * t + t**2 + 600 * c - 330 * EP2)
                                         * a**6 / 720))
    north = np.where(lat < 0, north + 10_000_000.0, north)
    return east, north, z
