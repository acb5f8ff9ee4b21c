"""Scan-to-submap registration: robust point-to-line ICP against the submap's reference cloud.

The reference cloud is every registered scan point of the submap (plus the previous submap's
points near the new origin, so the first scans of a submap have something to match), averaged
per 3 cm voxel. Each reference point carries a line normal from a local PCA of its neighbours;
scan points are pulled onto those lines (point-to-line, Censi's PLICP idea) or, where the
neighbourhood is no line, onto the point itself.

Outlier rejection is a Cauchy robust kernel whose scale is a few centimetres: a person or another
robot in the scan produces residuals of decimetres and gets almost no weight, so it cannot pull
the pose. Correspondences are searched within a radius that shrinks over the iterations. When
ICP fails (too few inliers), a brute-force correlative search around the prior counts inliers
on a small (x, y, theta) lattice, all candidates in one KD-tree query, and ICP restarts from the
best candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agent.geometry import wrap_angle
from agent.slam.options import RegistrationOptions


def voxel_filter(points: NDArray[np.float64], voxel: float) -> NDArray[np.float64]:
    """The first point in each ``voxel`` square, in input order (keeps the beam ordering)."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    flat = keys[:, 0] * 1_000_003 + keys[:, 1]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def voxel_mean(
    points: NDArray[np.float64], weights: NDArray[np.float64], voxel: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Weighted mean point and summed weight per ``voxel`` square."""
    keys = np.floor(points / voxel).astype(np.int64)
    flat = keys[:, 0] * 1_000_003 + keys[:, 1]
    uniq, inv = np.unique(flat, return_inverse=True)
    w = np.bincount(inv, weights=weights, minlength=len(uniq))
    x = np.bincount(inv, weights=weights * points[:, 0], minlength=len(uniq)) / w
    y = np.bincount(inv, weights=weights * points[:, 1], minlength=len(uniq)) / w
    return np.stack([x, y], axis=-1), w


class ReferenceCloud:
    """The submap's points to register against, with a KD-tree and per-point line normals."""

    def __init__(self, options: RegistrationOptions | None = None) -> None:
        self.options = options or RegistrationOptions()
        self.points = np.zeros((0, 2))
        self.weights = np.zeros(0)
        self._pending: list[NDArray[np.float64]] = []
        self.tree: cKDTree | None = None
        self.normals = np.zeros((0, 2))
        self.is_line = np.zeros(0, dtype=bool)
        self._since_rebuild = 0

    def __len__(self) -> int:
        return len(self.points) + sum(len(p) for p in self._pending)

    def add(self, points: NDArray[np.float64]) -> None:
        """Queue registered points (submap frame); they join the tree at the next rebuild."""
        if len(points):
            self._pending.append(np.asarray(points, dtype=np.float64))
        self._since_rebuild += 1

    def needs_rebuild(self) -> bool:
        return self.tree is None or self._since_rebuild >= self.options.rebuild_every

    def rebuild(self, keep: NDArray[np.bool_] | None = None) -> None:
        """Merge the queued points, drop those where ``keep`` (aligned with ``self.points``
        before merging) is False, average per voxel, rebuild the tree and the normals."""
        pts, w = self.points, self.weights
        if keep is not None:
            pts, w = pts[keep], w[keep]
        if self._pending:
            new = np.concatenate(self._pending)
            pts = np.concatenate([pts, new])
            w = np.concatenate([w, np.ones(len(new))])
            self._pending = []
        self._since_rebuild = 0
        if len(pts) == 0:
            self.points, self.weights, self.tree = pts, w, None
            return
        self.points, self.weights = voxel_mean(pts, w, self.options.reference_voxel)
        self.tree = cKDTree(self.points)
        self._fit_normals()

    def _fit_normals(self) -> None:
        n = len(self.points)
        k = min(self.options.normal_neighbours, n)
        if k < 3:
            self.normals = np.tile([1.0, 0.0], (n, 1))
            self.is_line = np.zeros(n, dtype=bool)
            return
        _, idx = self.tree.query(self.points, k=k)
        nb = self.points[idx]  # (n, k, 2)
        d = nb - nb.mean(axis=1, keepdims=True)
        a = np.mean(d[..., 0] ** 2, axis=1)
        b = np.mean(d[..., 0] * d[..., 1], axis=1)
        c = np.mean(d[..., 1] ** 2, axis=1)
        phi = 0.5 * np.arctan2(2 * b, a - c)  # direction of the major axis
        half = 0.5 * (a + c)
        rad = np.sqrt((0.5 * (a - c)) ** 2 + b**2)
        lmax, lmin = half + rad, np.maximum(half - rad, 0.0)
        self.normals = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
        thick = np.sqrt(lmin / np.maximum(lmax, 1e-12))
        self.is_line = (thick < self.options.max_line_thickness) & (lmax > 1e-6)


@dataclass(frozen=True, slots=True)
class RegistrationResult:
    """The registered pose in the submap frame, its covariance, and how well it fit."""

    pose: NDArray[np.float64]
    covariance: NDArray[np.float64]
    inlier_fraction: float
    iterations: int
    ok: bool
    searched: bool = False


class ScanRegistration:
    """Registers scans (robot-frame points) against a ReferenceCloud from a prior pose."""

    def __init__(self, options: RegistrationOptions | None = None) -> None:
        self.options = options or RegistrationOptions()

    def prepare(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Thin a scan's robot-frame points for matching."""
        o = self.options
        pts = voxel_filter(points, o.scan_voxel)
        if len(pts) > o.max_scan_points:
            pick = np.linspace(0, len(pts) - 1, o.max_scan_points).round().astype(np.int64)
            pts = pts[pick]
        return pts

    def register(
        self, points: NDArray[np.float64], reference: ReferenceCloud, prior: NDArray[np.float64]
    ) -> RegistrationResult:
        """ICP from ``prior``; on failure a correlative search seeds a second ICP."""
        o = self.options
        prior = np.asarray(prior, dtype=np.float64)
        if reference.tree is None or len(points) < o.min_points:
            return RegistrationResult(prior, np.eye(3), 0.0, 0, False)
        res = self._icp(points, reference, prior)
        if res.ok:
            return res
        seed = self._correlative_search(points, reference, prior)
        res2 = self._icp(points, reference, seed)
        if res2.inlier_fraction > res.inlier_fraction:
            return RegistrationResult(res2.pose, res2.covariance, res2.inlier_fraction,
                                      res2.iterations, res2.ok, searched=True)
        return res

    def _icp(
        self, pts: NDArray[np.float64], ref: ReferenceCloud, start: NDArray[np.float64]
    ) -> RegistrationResult:
        o = self.options
        pose = start.copy()
        c2 = o.robust_scale**2
        it = 0
        for it in range(1, o.max_iterations + 1):
            radius = max(o.min_correspondence, o.max_correspondence * 0.6 ** (it - 1))
            r, jac, w, _ = self._linearise(pts, ref, pose, radius, c2)
            if len(r) < o.min_points:
                return RegistrationResult(pose, np.eye(3), 0.0, it, False)
            jw = jac * w[:, None]
            h = jw.T @ jac + 1e-9 * np.eye(3)
            step = -np.linalg.solve(h, jw.T @ r)
            pose = pose + step
            pose[2] = wrap_angle(pose[2])
            if radius <= o.min_correspondence and abs(step[0]) + abs(step[1]) < o.converged_step \
                    and abs(step[2]) < o.converged_step:
                break
        r, jac, w, n_scan = self._linearise(pts, ref, pose, o.min_correspondence, c2)
        inliers = np.abs(r) < 3 * o.robust_scale
        # point-to-point rows come in pairs; count scan points, not rows, for the fraction
        frac = float(min(1.0, inliers.sum() / max(len(pts), 1))) if len(r) else 0.0
        ok = frac >= o.min_inlier_fraction and n_scan >= o.min_points
        cov = np.eye(3)
        if len(r) >= 3:
            jw = jac * w[:, None]
            h = jw.T @ jac
            sigma2 = max(float(np.sum(w * r * r) / max(np.sum(w), 1e-9)), o.residual_floor**2)
            try:
                cov = sigma2 * np.linalg.inv(h + 1e-9 * np.eye(3))
            except np.linalg.LinAlgError:
                ok = False
        return RegistrationResult(pose, cov, frac, it, bool(ok))

    def _linearise(
        self, pts: NDArray[np.float64], ref: ReferenceCloud, pose: NDArray[np.float64],
        radius: float, c2: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], int]:
        """Residual rows, their Jacobian and Cauchy weights at ``pose``."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        px, py = pts[:, 0], pts[:, 1]
        wx = pose[0] + c * px - s * py
        wy = pose[1] + s * px + c * py
        dist, j = ref.tree.query(np.stack([wx, wy], axis=-1), distance_upper_bound=radius)
        v = np.isfinite(dist)
        j = j[v]
        dx = wx[v] - ref.points[j, 0]
        dy = wy[v] - ref.points[j, 1]
        # derivative of the world point with respect to theta
        tx = -s * px[v] - c * py[v]
        ty = c * px[v] - s * py[v]
        line = ref.is_line[j]
        n = ref.normals[j[line]]
        r_line = n[:, 0] * dx[line] + n[:, 1] * dy[line]
        j_line = np.stack([n[:, 0], n[:, 1], n[:, 0] * tx[line] + n[:, 1] * ty[line]], axis=-1)
        pt = ~line
        k = int(pt.sum())
        r_pt = np.concatenate([dx[pt], dy[pt]])
        ones, zeros = np.ones(k), np.zeros(k)
        j_pt = np.concatenate([
            np.stack([ones, zeros, tx[pt]], axis=-1),
            np.stack([zeros, ones, ty[pt]], axis=-1),
        ])
        r = np.concatenate([r_line, r_pt])
        jac = np.concatenate([j_line, j_pt])
        w = 1.0 / (1.0 + r * r / c2)
        return r, jac, w, int(v.sum())

    def _correlative_search(
        self, pts: NDArray[np.float64], ref: ReferenceCloud, prior: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Best (x, y, theta) on a lattice around ``prior`` by inlier count (one tree query)."""
        lin = np.linspace(-0.4, 0.4, 9)
        ang = np.linspace(-0.15, 0.15, 13)
        gx, gy, gt = np.meshgrid(lin, lin, ang, indexing="ij")
        cand = np.stack([gx.ravel(), gy.ravel(), gt.ravel()], axis=-1) + prior
        c, s = np.cos(cand[:, 2])[:, None], np.sin(cand[:, 2])[:, None]
        wx = cand[:, 0:1] + c * pts[:, 0] - s * pts[:, 1]
        wy = cand[:, 1:2] + s * pts[:, 0] + c * pts[:, 1]
        dist, _ = ref.tree.query(np.stack([wx.ravel(), wy.ravel()], axis=-1),
                                 distance_upper_bound=0.1)
        score = np.isfinite(dist).reshape(len(cand), -1).sum(axis=1)
        # prefer the candidate closest to the prior among equal scores
        penalty = np.hypot(cand[:, 0] - prior[0], cand[:, 1] - prior[1]) * 1e-3
        return cand[int(np.argmax(score - penalty))].copy()
