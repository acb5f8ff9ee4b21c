"""The global map cut into world-aligned tiles, and which tiles changed since the last cut.

The console sends the page only what changed: each rebuild of the agent's global map is cut
into square tiles of ``TileOptions.size`` cells whose edges sit on multiples of the tile size
in the fleet frame's cell grid (so a map whose region grows keeps its tiles' identities), each
tile's R, G, B planes are hashed (plain slices of the map's planes: no interleaving for a tile
that did not change), and only tiles whose hash differs from the last cut are interleaved and
encoded (an RGB PNG: R occupancy, G navigation cost, B vertical cost; the page colours the
layers). A tile that no longer overlaps the map is reported as removed. Pure computation: no
I/O, no clocks.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.outputs import encode_png
from protocol.submap import UNKNOWN

#: fill outside the map: R unknown, no navigation or vertical cost
_FILL = np.array([UNKNOWN, 0, 0], dtype=np.uint8)


@dataclass(frozen=True, slots=True)
class TileOptions:
    size: int = 256
    """Cells per tile side (25.6 m at 10 cm): about 200 kB raw, a few kB as PNG."""
    max_tiles: int = 4096
    """Most tiles one map may cut into (a 16 x 16 km map at 10 cm cells); beyond, an error."""
    png_level: int = 1
    """zlib level of the tiles' PNGs: 1 takes a quarter of level 6's time for ~20 % more
    bytes, on loopback or a LAN (docs/web.md)."""


@dataclass(frozen=True, slots=True)
class Tile:
    """One tile: its index in the fleet-frame tile grid and its cells as an RGB PNG (rows
    north up, as images are)."""

    x: int
    y: int
    png: bytes


@dataclass(frozen=True, slots=True)
class TileDiff:
    """What changed between two cuts: new or changed tiles, and tiles no longer in the map."""

    changed: list[Tile]
    removed: list[tuple[int, int]]
    resolution: float
    size: int


def cell_index(gmap: GlobalMap) -> tuple[int, int]:
    """The fleet-frame cell index of the map's cell [0, 0] (origin / resolution, rounded)."""
    return (int(round(gmap.origin[0] / gmap.resolution)),
            int(round(gmap.origin[1] / gmap.resolution)))


def tile_planes(gmap: GlobalMap, tx: int, ty: int, size: int
                ) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """The R, G, B ``(size, size)`` planes of tile ``(tx, ty)``, rows growing with y; cells
    outside the map read as unknown. A tile inside the map is three contiguous copies of the
    map's slices (no interleaving: what :meth:`TileDiffer.diff` hashes for every tile)."""
    cx0, cy0 = cell_index(gmap)
    h, w = gmap.shape
    c0, r0 = tx * size - cx0, ty * size - cy0  # the tile's first column and row in the map
    a0, a1 = max(c0, 0), min(c0 + size, w)
    b0, b1 = max(r0, 0), min(r0 + size, h)
    chans = (gmap.r, gmap.g, gmap.b)
    if (a0, a1, b0, b1) == (c0, c0 + size, r0, r0 + size):
        return tuple(np.ascontiguousarray(ch[b0:b1, a0:a1]) for ch in chans)  # type: ignore
    out = []
    for ch, fill in zip(chans, _FILL, strict=True):
        plane = np.full((size, size), fill, dtype=np.uint8)
        if a1 > a0 and b1 > b0:
            plane[b0 - r0:b1 - r0, a0 - c0:a1 - c0] = ch[b0:b1, a0:a1]
        out.append(plane)
    return tuple(out)  # type: ignore[return-value]


def tile_cells(gmap: GlobalMap, tx: int, ty: int, size: int) -> NDArray[np.uint8]:
    """The ``(size, size, 3)`` cells of tile ``(tx, ty)``, rows growing with y; cells outside
    the map read as unknown."""
    return np.stack(tile_planes(gmap, tx, ty, size), axis=-1)


def tile_range(gmap: GlobalMap, size: int) -> tuple[range, range]:
    """Tile indices (x, y) that overlap the map."""
    cx0, cy0 = cell_index(gmap)
    h, w = gmap.shape
    return (range(cx0 // size, (cx0 + w - 1) // size + 1),
            range(cy0 // size, (cy0 + h - 1) // size + 1))


@dataclass(slots=True)
class TileDiffer:
    """Remembers the hash of every tile of the last cut; :meth:`diff` reports what changed."""

    options: TileOptions = field(default_factory=TileOptions)
    hashes: dict[tuple[int, int], bytes] = field(default_factory=dict)
    resolution: float | None = None

    def diff(self, gmap: GlobalMap, on_tile: Callable[[Tile], None] | None = None) -> TileDiff:
        """The tiles that changed since the last cut (``on_tile`` is called with each as soon
        as it is encoded, so a caller can send the first before the last is made)."""
        size = self.options.size
        if self.resolution is not None and gmap.resolution != self.resolution:
            self.hashes.clear()  # a new cell size: every tile is new
        self.resolution = float(gmap.resolution)
        xs, ys = tile_range(gmap, size)
        if len(xs) * len(ys) > self.options.max_tiles:
            raise ValueError(f"map of {gmap.shape} cells cuts into {len(xs) * len(ys)} tiles, "
                             f"more than {self.options.max_tiles}")
        seen: dict[tuple[int, int], bytes] = {}
        changed = []
        for ty in ys:
            for tx in xs:
                planes = tile_planes(gmap, tx, ty, size)
                hasher = hashlib.sha1(usedforsecurity=False)  # change detection (SHA-NI: fast)
                for plane in planes:
                    hasher.update(plane.data)
                h = seen[(tx, ty)] = hasher.digest()
                if self.hashes.get((tx, ty)) != h:  # interleaved and encoded only if changed
                    cells = np.stack(planes, axis=-1)
                    changed.append(Tile(tx, ty, encode_png(cells[::-1],
                                                           self.options.png_level)))
                    if on_tile is not None:
                        on_tile(changed[-1])
        removed = sorted(set(self.hashes) - set(seen))
        self.hashes = seen
        return TileDiff(changed, removed, self.resolution, size)

    def forget(self) -> None:
        """Next :meth:`diff` reports every tile as changed."""
        self.hashes.clear()
