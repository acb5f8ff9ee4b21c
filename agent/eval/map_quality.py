"""Map quality against the ground-truth raster.

* Occupied-cell precision and recall within a tolerance: an estimated occupied cell is correct if
  a true wall lies within ``tolerance`` of it; a true wall cell is recalled if an estimated
  occupied cell lies within ``tolerance``. Recall can be restricted to the cells the simulated
  lasers actually hit (``GroundTruth.seen``), since no map can contain walls nobody saw.
* Mean linear error of distinct features, like the paper's 0.57 m against aerial imagery: each
  ground-truth feature (a wall corner, door jamb or post) is located in the estimated map by
  correlating the true neighbourhood of the feature with the estimated map over a search window;
  the feature's linear error is the length of the best shift.

Maps are given as arrays with an ``origin`` (fleet-frame coordinates of the lower-left corner of
cell [0, 0]) and a ``resolution``; rows grow with y, as in a Submap or GlobalMap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.signal import fftconvolve

SCORED_OCCUPIED = 192
"""The scoring rule: uint8 occupancy at or above this is scored as occupied. Stricter than
the agent's obstacle rule (``protocol.submap.is_occupied``: R > 160, which the matcher and
builder use) so that a fused cell counts as a wall only when the map is fairly sure of it;
``protocol.submap.OCCUPIED`` (255) is the value an occupied cell is written with."""


def scored_occupied(occupancy: NDArray, threshold: int = SCORED_OCCUPIED) -> NDArray[np.bool_]:
    """Cells scored as occupied (a boolean array is taken as it is)."""
    a = np.asarray(occupancy)
    return a if a.dtype == bool else a >= threshold


def _cell_centres(mask: NDArray[np.bool_], origin, resolution: float) -> NDArray[np.float64]:
    rows, cols = np.nonzero(mask)
    return np.stack([origin[0] + (cols + 0.5) * resolution,
                     origin[1] + (rows + 0.5) * resolution], axis=-1)


def _sample(grid: NDArray, points: NDArray, origin, resolution: float,
            outside: float) -> NDArray:
    col = np.floor((points[:, 0] - origin[0]) / resolution).astype(np.int64)
    row = np.floor((points[:, 1] - origin[1]) / resolution).astype(np.int64)
    inside = (row >= 0) & (row < grid.shape[0]) & (col >= 0) & (col < grid.shape[1])
    out = np.full(len(points), outside, dtype=np.float64)
    out[inside] = grid[row[inside], col[inside]]
    return out


@dataclass(frozen=True)
class MapQuality:
    precision: float
    recall: float
    tolerance: float
    estimated_cells: int
    truth_cells: int

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0

    def summary(self) -> str:
        return (f"occupied cells within {self.tolerance:.2f} m: precision {self.precision:.3f}, "
                f"recall {self.recall:.3f} ({self.estimated_cells} estimated, "
                f"{self.truth_cells} true)")


def map_quality(estimated: NDArray, origin, resolution: float, truth: NDArray,
                truth_resolution: float = 0.1, truth_origin=(0.0, 0.0),
                tolerance: float = 0.2, truth_mask: NDArray | None = None,
                threshold: int = SCORED_OCCUPIED) -> MapQuality:
    """Precision and recall of the estimated map's occupied cells (see module docstring).

    ``truth_mask`` (same shape as ``truth``) limits recall to those true cells, e.g. the
    simulator's ``seen`` raster."""
    est = scored_occupied(estimated, threshold)
    tru = scored_occupied(truth, threshold)
    if truth_mask is not None:
        if truth_mask.shape != tru.shape:
            raise ValueError(f"truth_mask shape {truth_mask.shape} != truth {tru.shape}")
        recall_cells = tru & truth_mask
    else:
        recall_cells = tru
    dist_to_truth = ndimage.distance_transform_edt(~tru) * truth_resolution
    dist_to_est = ndimage.distance_transform_edt(~est) * resolution
    est_pts = _cell_centres(est, origin, resolution)
    tru_pts = _cell_centres(recall_cells, truth_origin, truth_resolution)
    # A cell-centre sample carries up to half a cell of quantisation; allow for it.
    slack = 0.5 * max(resolution, truth_resolution)
    d1 = _sample(dist_to_truth, est_pts, truth_origin, truth_resolution, np.inf)
    d2 = _sample(dist_to_est, tru_pts, origin, resolution, np.inf)
    precision = float(np.mean(d1 <= tolerance + slack)) if len(d1) else 0.0
    recall = float(np.mean(d2 <= tolerance + slack)) if len(d2) else 0.0
    return MapQuality(precision=precision, recall=recall, tolerance=tolerance,
                      estimated_cells=len(est_pts), truth_cells=len(tru_pts))


@dataclass(frozen=True)
class FeatureErrors:
    errors: NDArray[np.float64]
    """Per feature linear error (m); NaN where the feature is not in the estimated map."""
    features: NDArray[np.float64]

    @property
    def found(self) -> int:
        return int(np.isfinite(self.errors).sum())

    @property
    def mean(self) -> float:
        e = self.errors[np.isfinite(self.errors)]
        return float(e.mean()) if len(e) else float("nan")

    @property
    def median(self) -> float:
        e = self.errors[np.isfinite(self.errors)]
        return float(np.median(e)) if len(e) else float("nan")

    def summary(self) -> str:
        return (f"mean linear error {self.mean:.3f} m (median {self.median:.3f} m) over "
                f"{self.found} of {len(self.features)} features")


def feature_errors(estimated: NDArray, origin, resolution: float, truth: NDArray,
                   features: NDArray, truth_resolution: float = 0.1,
                   truth_origin=(0.0, 0.0), window: float = 2.5, search: float = 2.0,
                   min_cells: int = 12, unique: float = 0.5, ambiguity: float = 0.8,
                   threshold: int = SCORED_OCCUPIED) -> FeatureErrors:
    """Locate each true feature ``(F, 2)`` in the estimated map (see module docstring).

    The estimated map is resampled onto the truth grid around each feature; a feature counts as
    found when its estimated neighbourhood holds at least ``min_cells`` occupied cells, the
    best correlation explains at least a third of the true neighbourhood, and no shift more
    than ``unique`` metres from the best scores ``ambiguity`` of it or more (a feature that
    cannot be told from its neighbour is not distinct in this map)."""
    est = scored_occupied(estimated, threshold)
    tru = scored_occupied(truth, threshold)
    res = truth_resolution
    w, s = int(round(window / res)), int(round(search / res))
    # Offsets of a (2(w+s)+1)^2 neighbourhood on the truth grid, shared by every feature.
    big = np.arange(-(w + s), w + s + 1)
    gy, gx = np.meshgrid(big, big, indexing="ij")
    errors = np.full(len(features), np.nan)
    for k, (fx, fy) in enumerate(np.asarray(features, dtype=np.float64)):
        c_col = int(np.floor((fx - truth_origin[0]) / res))
        c_row = int(np.floor((fy - truth_origin[1]) / res))
        rows, cols = c_row + gy, c_col + gx
        inside = (rows >= 0) & (rows < tru.shape[0]) & (cols >= 0) & (cols < tru.shape[1])
        t_big = np.zeros(gy.shape, dtype=np.float64)
        t_big[inside] = tru[rows[inside], cols[inside]]
        template = t_big[s:s + 2 * w + 1, s:s + 2 * w + 1]
        if template.sum() < min_cells:
            continue
        pts = np.stack([truth_origin[0] + (cols.ravel() + 0.5) * res,
                        truth_origin[1] + (rows.ravel() + 0.5) * res], axis=-1)
        e_big = _sample(est, pts, origin, resolution, 0.0).reshape(gy.shape)
        if e_big.sum() < min_cells:
            continue
        # Zero-mean template: estimated cells on the true walls raise the score, cells where
        # the truth is empty lower it, so clutter (a person's trail, another robot) cannot pull
        # the best shift towards itself the way a plain correlation lets it.
        blurred = ndimage.gaussian_filter(template, 1.0)
        zero_mean = blurred - blurred.mean()
        e_big = ndimage.gaussian_filter(e_big, 1.0)
        score = fftconvolve(e_big, zero_mean[::-1, ::-1], mode="valid")   # (2s+1, 2s+1)
        # Found only if the best shift explains a third of what the truth itself would score.
        if score.max() < (blurred * zero_mean).sum() / 3.0:
            continue
        best = np.flatnonzero(score >= score.max() - 1e-9)
        dr, dc = np.unravel_index(best, score.shape)
        shift = np.hypot(dr - s, dc - s)
        pick = int(np.argmin(shift))
        # Ambiguous (a wall seen only along its length, repeated stalls): another shift more
        # than `unique` metres away scores nearly as well. Such a feature is not located.
        side = np.arange(2 * s + 1)
        away = np.hypot(side[:, None] - dr[pick], side[None, :] - dc[pick]) * res > unique
        if away.any() and score[away].max() >= ambiguity * score.max():
            continue
        errors[k] = float(shift[pick] * res)
    return FeatureErrors(errors=errors, features=np.asarray(features, dtype=np.float64))
