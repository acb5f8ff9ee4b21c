"""Options of the global-map builder (one frozen dataclass, Cartographer style).

The defaults are the one profile for every environment; nothing here is tuned to a log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class BuilderOptions:
    """How submaps are fused into the global map, and how much memory a render may take."""

    resolution: float = 0.1
    """Output cell size (m). Submaps of another resolution are resampled (nearest cell)."""
    tile_size: int = 32
    """Output cells per tile side. Tiles are the unit of incremental re-rendering and of the
    per-tile submap lists the shader walks. Must be 32 (the shader's tile)."""
    certainty_weight_m2: float = 400.0
    """Depth cost of a fully uncertain cell (R just off 128), in squared metres of distance
    from a submap's origin: a certain cell 20 m from its submap's origin still beats a barely
    known cell at the origin."""
    age_weight_m2_per_s: float = 0.01
    """Depth cost of one second of submap age, in squared metres: of two equally certain cells
    at the same distance the newer one wins, so changes in the world show through."""
    blur_sigma_m: float = 0.2
    """Standard deviation (m) of the Gaussian blur of occupied cells that makes the G channel
    (navigation cost). Realised as a binomial kernel of ``2 * round(2 sigma^2)`` + 1 taps."""
    move_threshold_m: float = 0.02
    """A submap whose optimised position moved less than this (and turned less than
    ``turn_threshold_rad``) keeps the pose it was last rendered at: its tiles are not redrawn."""
    turn_threshold_rad: float = 0.002
    memory_limit_mb: float = 192.0
    """Upper bound on what one render holds (output arrays, GPU raster, readback). A map whose
    area needs more is rendered as a sliding window of the largest size that fits, centred on
    the fleet's recent activity (``window.choose_region``), unless an explicit window is asked
    for (which must fit)."""
    store_limit_mb: float = 480.0
    """What the grids of one render's submaps may take, 2 bytes per cell (about 2000 typical
    submaps of 120 000 cells): the automatic window shrinks until they fit, an asked-for
    window over it is refused. It bounds a render's work (a full render uploads them, in
    batches), and is the store's hard bound: the store holds ``resident_limit_mb``, more only
    for a single tile whose lists need more (in the NumPy path: each of its pools of seen
    16 x 16 blocks of R, of B; on the GPU: one texture, also bounded by the device's
    largest)."""
    resident_limit_mb: float = 48.0
    """What the submap store holds resident (on the GPU their grids, 2 bytes per cell): the
    grids a render's tiles read, up to this; a render reading more draws its tiles in
    batches that each fit, uploading each batch's grids (``batches.tile_batches``). So the
    builder's memory is a working set, not the map's grids (``store_limit_mb`` bounds those of
    one render: the window)."""
    chunk_tiles: int = 8
    """The full-map region is snapped outward to multiples of this many tiles, so that a map
    growing by a few cells keeps its region (and its cached tiles)."""
    use_gpu: bool = True
    """Use the WGSL shader when an adapter exists; False forces the NumPy reference."""

    def __post_init__(self) -> None:
        checks = {
            "resolution": self.resolution > 0,
            "certainty_weight_m2": self.certainty_weight_m2 >= 0,
            "age_weight_m2_per_s": self.age_weight_m2_per_s >= 0,
            "blur_sigma_m": self.blur_sigma_m >= 0,
            "move_threshold_m": self.move_threshold_m >= 0,
            "turn_threshold_rad": self.turn_threshold_rad >= 0,
            "memory_limit_mb": self.memory_limit_mb > 0,
            "store_limit_mb": 0 < self.store_limit_mb <= 4096,
            "resident_limit_mb": 0 < self.resident_limit_mb <= 4096,
            "chunk_tiles": self.chunk_tiles >= 1,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(float(value))):
                raise ValueError(f"BuilderOptions.{name} is out of range: {value!r}")
        if self.tile_size != 32:
            raise ValueError(f"BuilderOptions.tile_size must be 32 (the shader's tile), "
                             f"got {self.tile_size}")
        if self.blur_taps_half > 12:
            raise ValueError(f"BuilderOptions.blur_sigma_m={self.blur_sigma_m} needs a kernel "
                             f"wider than 25 taps at {self.resolution} m; at most "
                             f"{math.sqrt(6) * self.resolution:.3f} m is supported")

    @property
    def blur_taps_half(self) -> int:
        """Half-width n of the binomial blur kernel (2n + 1 taps, variance n / 2 cells^2)."""
        sigma_cells = self.blur_sigma_m / self.resolution
        return int(round(2.0 * sigma_cells * sigma_cells))
