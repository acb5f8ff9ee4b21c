"""The rendered global map: R, G, B arrays on a georeferenced grid, and region extraction."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.submap import FREE_THRESHOLD, OCCUPIED_THRESHOLD, UNKNOWN

CHANNELS = ("r", "g", "b")


@dataclass(slots=True)
class GlobalMap:
    """A rendered map (or window of it) in the fleet frame.

    ``r``: occupancy likelihood (0 free, 128 unknown, 255 occupied), ``g``: navigation cost
    (Gaussian blur of occupied cells), ``b``: vertical cost. Arrays are ``(rows, cols)`` uint8
    with rows growing with y; cell ``[row, col]`` covers ``origin + (col, row) * resolution``
    plus one cell. ``datum`` is the fleet datum (UTM easting, northing) the fleet frame is
    relative to, when known. ``windowed`` is True when the map is a window of a larger area.
    """

    r: NDArray[np.uint8]
    g: NDArray[np.uint8]
    b: NDArray[np.uint8]
    origin: tuple[float, float]
    resolution: float
    datum: tuple[float, float] | None = None
    windowed: bool = False
    submaps: int = 0
    """How many submaps contributed candidates to this render."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.r.shape  # type: ignore[return-value]

    def bounds(self) -> tuple[float, float, float, float]:
        h, w = self.shape
        x0, y0 = self.origin
        return x0, y0, x0 + w * self.resolution, y0 + h * self.resolution

    def channel(self, name: str) -> NDArray[np.uint8]:
        if name not in CHANNELS:
            raise ValueError(f"GlobalMap: unknown channel {name!r}; have {CHANNELS}")
        return getattr(self, name)

    def trinary(self) -> NDArray[np.int8]:
        """ROS-style occupancy: 100 occupied, 0 free, -1 unknown (same thresholds as submaps)."""
        out = np.full(self.shape, -1, dtype=np.int8)
        out[self.r < FREE_THRESHOLD] = 0
        out[self.r > OCCUPIED_THRESHOLD] = 100
        return out

    def extract(self, bounds: tuple[float, float, float, float] | None = None,
                channel: str = "r", resolution: float | None = None
                ) -> tuple[NDArray[np.uint8], tuple[float, float], float]:
        """One channel of a region at a resolution: ``(array, origin, resolution)``.

        ``bounds`` ``(xmin, ymin, xmax, ymax)`` is snapped outward to whole cells and clipped to
        the map (outside cells read as unknown). ``resolution`` must be a whole multiple of the
        map's: cells are merged in blocks, conservatively for navigation: R takes occupied if
        any cell is occupied, else free if any is free, else unknown; G and B take the maximum.
        """
        data = self.channel(channel)
        factor = 1
        if resolution is not None:
            ratio = resolution / self.resolution
            factor = int(round(ratio))
            if factor < 1 or abs(ratio - factor) > 1e-6:
                raise ValueError(f"GlobalMap.extract: resolution {resolution} is not a whole "
                                 f"multiple of the map's {self.resolution}")
        if bounds is None:
            bounds = self.bounds()
        xmin, ymin, xmax, ymax = bounds
        if not (np.all(np.isfinite(bounds)) and xmax > xmin and ymax > ymin):
            raise ValueError(f"GlobalMap.extract: bounds {bounds} must be finite, non-empty")
        step = self.resolution * factor
        eps = 1e-6  # bounds on the lattice stay on it despite float rounding
        c0 = int(np.floor((xmin - self.origin[0]) / step + eps)) * factor
        r0 = int(np.floor((ymin - self.origin[1]) / step + eps)) * factor
        c1 = int(np.ceil((xmax - self.origin[0]) / step - eps)) * factor
        r1 = int(np.ceil((ymax - self.origin[1]) / step - eps)) * factor
        fill = UNKNOWN if channel == "r" else 0
        out = np.full((r1 - r0, c1 - c0), fill, dtype=np.uint8)
        h, w = self.shape
        sr0, sr1, sc0, sc1 = max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)
        if sr1 > sr0 and sc1 > sc0:
            out[sr0 - r0:sr1 - r0, sc0 - c0:sc1 - c0] = data[sr0:sr1, sc0:sc1]
        origin = (self.origin[0] + c0 * self.resolution, self.origin[1] + r0 * self.resolution)
        if factor == 1:
            return out, origin, self.resolution
        blocks = out.reshape(out.shape[0] // factor, factor, out.shape[1] // factor, factor)
        if channel != "r":
            return blocks.max(axis=(1, 3)), origin, step
        occ = (blocks > OCCUPIED_THRESHOLD).any(axis=(1, 3))
        free = (blocks < FREE_THRESHOLD).any(axis=(1, 3))
        merged = np.where(occ, blocks.max(axis=(1, 3)),
                          np.where(free, blocks.min(axis=(1, 3)), UNKNOWN)).astype(np.uint8)
        return merged, origin, step
