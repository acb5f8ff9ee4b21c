"""Scan-to-submap registration: robust point-to-line ICP against the submap's reference cloud.

The reference cloud is every registered scan point of the submap (plus the previous submap's
points near the new origin, so the first scans of a submap have something to match), averaged
per 3 cm voxel. Each reference point carries a line normal from a local PCA of its neighbours
along the scan it came from (cheap: no KD-tree query), averaged over the scans that saw it;
scan points are pulled onto those lines (point-to-line, Censi's PLICP idea) or, where the
neighbourhood is no line, onto the point itself. A scan registered far from the previous one
also pairs its far points (beyond ``far_range``) point-to-point with voxels no line reached.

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
from scipy import ndimage
from scipy.spatial import cKDTree

from agent.geometry import wrap_angle
from agent.slam.options import RegistrationOptions

_POINT_ROWS = np.array([1.0, 0.0])
"""The normal given to a point-to-point pair: its two rows then span both axes."""


def voxel_filter(points: NDArray[np.float64], voxel: float) -> NDArray[np.float64]:
    """The first point in each ``voxel`` square, in input order (keeps the beam ordering)."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    flat = keys[:, 0] * 1_000_003 + keys[:, 1]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def voxel_mean(
    points: NDArray[np.float64], weights: NDArray[np.float64], voxel: float,
    normal_sums: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Weighted mean point, summed weight and summed normals per ``voxel`` square."""
    keys = np.floor(points / voxel).astype(np.int64)
    flat = keys[:, 0] * 1_000_003 + keys[:, 1]
    uniq, inv = np.unique(flat, return_inverse=True)
    w = np.bincount(inv, weights=weights, minlength=len(uniq))
    x = np.bincount(inv, weights=weights * points[:, 0], minlength=len(uniq)) / w
    y = np.bincount(inv, weights=weights * points[:, 1], minlength=len(uniq)) / w
    nx = np.bincount(inv, weights=normal_sums[:, 0], minlength=len(uniq))
    ny = np.bincount(inv, weights=normal_sums[:, 1], minlength=len(uniq))
    return np.stack([x, y], axis=-1), w, np.stack([nx, ny], axis=-1)


def scan_normals(
    points: NDArray[np.float64], sensor_xy: NDArray[np.float64], options: RegistrationOptions
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Line normals of scan points from their neighbours in beam order (no KD-tree needed).

    ``points`` ``(N, 2)`` must be in beam order. Each point's line is the PCA of the points up
    to ``half`` beams either side that lie within ``normal_radius`` of it; a point whose
    neighbourhood is too thick (a corner, clutter) or too small is flagged as no line. Normals
    face the sensor, so normals of one surface seen in many scans average instead of cancelling.
    The third result flags points with at least two neighbours: an isolated return (a far wall
    seen at a grazing angle, beams metres apart) is no good partner for point-to-point
    matching, whose nearest neighbour would then lie anywhere along that wall and bias the
    match along it.
    """
    n = len(points)
    half = options.normal_neighbours // 2
    if n < 3:
        return np.tile([1.0, 0.0], (n, 1)), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    offs = np.arange(-half, half + 1)
    idx = np.clip(np.arange(n)[:, None] + offs[None, :], 0, n - 1)
    nb = points[idx]  # (n, k, 2)
    d = nb - points[:, None, :]
    use = (np.einsum("nki,nki->nk", d, d) <= options.normal_radius**2).astype(np.float64)
    cnt = use.sum(axis=1)
    mean = np.einsum("nk,nki->ni", use, nb) / cnt[:, None]
    c = (nb - mean[:, None, :]) * use[..., None]
    a = np.einsum("nk,nk->n", c[..., 0], c[..., 0]) / cnt
    b = np.einsum("nk,nk->n", c[..., 0], c[..., 1]) / cnt
    cc = np.einsum("nk,nk->n", c[..., 1], c[..., 1]) / cnt
    phi = 0.5 * np.arctan2(2 * b, a - cc)  # direction of the major axis
    half_tr = 0.5 * (a + cc)
    rad = np.sqrt((0.5 * (a - cc)) ** 2 + b**2)
    lmax, lmin = half_tr + rad, np.maximum(half_tr - rad, 0.0)
    normals = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    toward = np.einsum("ni,ni->n", normals, sensor_xy[None, :] - points)
    normals[toward < 0] *= -1.0
    thick = np.sqrt(lmin / np.maximum(lmax, 1e-12))
    is_line = (thick < options.max_line_thickness) & (cnt >= 3) & (lmax > 1e-6)
    return normals, is_line, cnt >= 3


class ReferenceCloud:
    """The submap's points to register against, with a KD-tree and per-point line normals.

    Points arrive with their scan-order normals; per voxel the points are averaged and the
    (sensor-facing) normals of line points summed, so a voxel is a line only where its scans
    agree on the direction of the surface, and a voxel of non-line points only has a zero
    normal.
    """

    def __init__(self, options: RegistrationOptions | None = None) -> None:
        self.options = options or RegistrationOptions()
        self.points = np.zeros((0, 2))
        self.weights = np.zeros(0)
        self.normal_sums = np.zeros((0, 2))
        self._pending: list[tuple[NDArray, NDArray, NDArray]] = []
        self.tree: cKDTree | None = None
        self.normals = np.zeros((0, 2))
        self.is_line = np.zeros(0, dtype=bool)
        self._since_rebuild = 0

    def __len__(self) -> int:
        return len(self.points) + sum(len(p[0]) for p in self._pending)

    def add(self, points: NDArray[np.float64], normals: NDArray[np.float64],
            is_line: NDArray[np.bool_]) -> None:
        """Queue registered points (submap frame) with their normals; they join the tree at
        the next rebuild."""
        if len(points):
            self._pending.append((np.asarray(points, dtype=np.float64), normals, is_line))
        self._since_rebuild += 1

    @property
    def queued(self) -> int:
        """Scans added since the last rebuild (their points are not matched yet)."""
        return self._since_rebuild

    def needs_rebuild(self) -> bool:
        return self.tree is None or self._since_rebuild >= self.options.rebuild_every

    def subset(self, keep: NDArray[np.bool_], pose_inverse: NDArray[np.float64] | None = None
               ) -> ReferenceCloud:
        """A new cloud of the kept points, optionally moved into another frame by the pose
        ``pose_inverse`` (points and normals), rebuilt and ready to match."""
        out = ReferenceCloud(self.options)
        pts, ns = self.points[keep], self.normal_sums[keep]
        if pose_inverse is not None:
            c, s = np.cos(pose_inverse[2]), np.sin(pose_inverse[2])
            rot = np.array([[c, -s], [s, c]])
            pts = pts @ rot.T + pose_inverse[:2]
            ns = ns @ rot.T
        out.points, out.weights, out.normal_sums = pts, self.weights[keep], ns
        out.rebuild()
        return out

    def rebuild(self, keep: NDArray[np.bool_] | None = None) -> None:
        """Merge the queued points, drop those where ``keep`` (aligned with ``self.points``
        before merging) is False, average per voxel and rebuild the tree."""
        pts, w, ns = self.points, self.weights, self.normal_sums
        if keep is not None:
            pts, w, ns = pts[keep], w[keep], ns[keep]
        if self._pending:
            new_p = np.concatenate([p[0] for p in self._pending])
            new_n = np.concatenate([p[1] * np.where(p[2], 1.0, 0.0)[:, None]
                                    for p in self._pending])
            pts = np.concatenate([pts, new_p])
            w = np.concatenate([w, np.ones(len(new_p))])
            ns = np.concatenate([ns, new_n])
            self._pending = []
        self._since_rebuild = 0
        if len(pts) == 0:
            self.points, self.weights, self.normal_sums, self.tree = pts, w, ns, None
            self.normals, self.is_line = np.zeros((0, 2)), np.zeros(0, dtype=bool)
            return
        self.points, self.weights, self.normal_sums = voxel_mean(
            pts, w, self.options.reference_voxel, ns)
        self.tree = cKDTree(self.points)
        length = np.hypot(self.normal_sums[:, 0], self.normal_sums[:, 1])
        self.normals = self.normal_sums / np.maximum(length, 1e-12)[:, None]
        # agreeing normals sum to nearly their count; disagreeing ones (a thin pole seen from
        # two sides, a corner) cancel
        self.is_line = length >= 0.7 * self.weights

    def raster(self, cell: float, box: NDArray[np.float64]
               ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
        """Likelihood raster of the points inside ``box`` (``[[x0, y0], [x1, y1]]``): each
        point a Gaussian of one ``cell`` (peak 1, overlaps clipped at 1), in ``cell`` squares,
        zero on the border; and the raster's origin."""
        lo = np.floor(box[0] / cell) * cell - cell
        shape = np.ceil((box[1] - lo) / cell).astype(np.int64) + 2
        inside = np.all((self.points >= lo + cell) & (self.points < lo + (shape - 1) * cell),
                        axis=1)
        cols, rows = ((self.points[inside] - lo) / cell).astype(np.int64).T
        hits = np.zeros((int(shape[1]), int(shape[0])), dtype=np.float32)
        hits[rows, cols] = 1.0
        values = ndimage.gaussian_filter(hits, 1.0, truncate=3.0) * np.float32(2 * np.pi)
        np.minimum(values, 1.0, out=values)
        values[[0, -1], :] = 0.0
        values[:, [0, -1]] = 0.0
        return values, lo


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
        self, points: NDArray[np.float64], reference: ReferenceCloud, prior: NDArray[np.float64],
        prior_covariance: NDArray[np.float64] | None = None, far_apart: bool = False,
    ) -> RegistrationResult:
        """ICP from ``prior``; where ``prior_covariance`` is wider than ICP's basin (and
        ``prior_search`` is on), also ICP from the best pose of a lattice search over the
        prior's uncertainty, the one with more inliers kept; on failure a correlative search
        seeds a last ICP. ``far_apart``: the scan is far from the previous one, so its points
        beyond ``far_range`` of the robot also pair point-to-point with voxels no line
        reached."""
        o = self.options
        prior = np.asarray(prior, dtype=np.float64)
        if reference.tree is None or len(points) < o.min_points:
            return RegistrationResult(prior, np.eye(3), 0.0, 0, False)
        far = o.far_range if far_apart else 0.0
        res = self._icp(points, reference, prior, far)
        window = self._search_window(prior_covariance)
        if window is not None:
            seed = self._prior_search(points, reference, prior, *window)
            res2 = self._icp(points, reference, seed, far)
            if res2.inlier_fraction > res.inlier_fraction:
                res = RegistrationResult(res2.pose, res2.covariance, res2.inlier_fraction,
                                         res2.iterations, res2.ok, searched=True)
        if res.ok:
            return res
        seed = self._correlative_search(points, reference, prior)
        res2 = self._icp(points, reference, seed, far)
        if res2.inlier_fraction > res.inlier_fraction:
            return RegistrationResult(res2.pose, res2.covariance, res2.inlier_fraction,
                                      res2.iterations, res2.ok, searched=True)
        return res

    def _search_window(self, cov: NDArray[np.float64] | None) -> tuple[float, float] | None:
        """Half-widths (m, rad) of the prior search, or None where ICP's basin covers the
        prior's uncertainty."""
        o = self.options
        if not o.prior_search or cov is None:
            return None
        cov = np.asarray(cov, dtype=np.float64)
        k = o.prior_search_sigmas
        half_m = k * float(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0)))
        half_rad = k * float(np.sqrt(max(cov[2, 2], 0.0)))
        if half_m <= o.min_correspondence and half_rad <= np.radians(o.prior_search_basin_deg):
            return None
        return (float(np.clip(half_m, o.prior_search_cell, o.prior_search_max_m)),
                float(np.clip(half_rad, np.radians(o.prior_search_step_deg),
                              np.radians(o.prior_search_max_deg))))

    def _prior_search(
        self, pts: NDArray[np.float64], ref: ReferenceCloud, prior: NDArray[np.float64],
        half_m: float, half_rad: float,
    ) -> NDArray[np.float64]:
        """Best pose by summed raster likelihood (``ReferenceCloud.raster`` over what the scan
        can reach) on a lattice of at most 17 x 17 translations and 41 headings around
        ``prior`` (steps widen with the window; ICP refines)."""
        o = self.options
        cell = o.prior_search_cell
        if len(pts) > o.prior_search_points:
            pts = pts[np.linspace(0, len(pts) - 1, o.prior_search_points).round().astype(int)]
        reach = float(np.hypot(pts[:, 0], pts[:, 1]).max()) + half_m + cell
        values, lo = ref.raster(cell, np.array([prior[:2] - reach, prior[:2] + reach]))
        h, w = values.shape
        t_step = max(1, int(np.ceil(half_m / cell / 8)))
        n_t = int(np.ceil(half_m / cell / t_step))
        offs = np.arange(-n_t, n_t + 1) * t_step
        a_step = max(np.radians(o.prior_search_step_deg), half_rad / 20)
        n_a = int(np.ceil(half_rad / a_step))
        angles = prior[2] + np.arange(-n_a, n_a + 1) * a_step
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        u = ((prior[0] + c * pts[:, 0] - s * pts[:, 1] - lo[0]) / cell).astype(np.int64)
        v = ((prior[1] + s * pts[:, 0] + c * pts[:, 1] - lo[1]) / cell).astype(np.int64)
        cols = np.clip(u[:, :, None, None] + offs[None, None, :, None], 0, w - 1)
        rows = np.clip(v[:, :, None, None] + offs[None, None, None, :], 0, h - 1)
        score = values[rows, cols].sum(axis=1)  # (angles, dx, dy)
        ia, ix, iy = np.unravel_index(int(np.argmax(score)), score.shape)
        return np.array([prior[0] + offs[ix] * cell, prior[1] + offs[iy] * cell,
                         wrap_angle(angles[ia])])

    def _icp(
        self, pts: NDArray[np.float64], ref: ReferenceCloud, start: NDArray[np.float64],
        far: float = 0.0,
    ) -> RegistrationResult:
        """Gauss-Newton on robust point-to-line residuals; each KD-tree query of the
        correspondences is followed by ``steps_per_query`` Gauss-Newton steps. ``far``: see
        ``_correspond``."""
        o = self.options
        pose = start.copy()
        c2 = o.robust_scale**2
        it = 0
        for it in range(1, o.max_iterations + 1):
            radius = max(o.min_correspondence, o.max_correspondence * 0.5 ** (it - 1))
            corr = self._correspond(pts, ref, pose, radius, far)
            if len(corr[0]) < o.min_points:
                return RegistrationResult(pose, np.eye(3), 0.0, it, False)
            done = False
            for _ in range(o.steps_per_query):
                h, g, _, _ = self._normal_equations(corr, pose, c2)
                step = -np.linalg.solve(h + 1e-9 * np.eye(3), g)
                pose = pose + step
                pose[2] = wrap_angle(pose[2])
                done = abs(step[0]) + abs(step[1]) < o.converged_step and \
                    abs(step[2]) < o.converged_step
                if done:
                    break
            if done and radius <= o.min_correspondence:
                break
        if not (done and radius <= o.min_correspondence):
            corr = self._correspond(pts, ref, pose, o.min_correspondence, far)
        n_corr = len(corr[0])
        if n_corr < 3:
            return RegistrationResult(pose, np.eye(3), 0.0, it, False)
        h, _, chi, wsum = self._normal_equations(corr, pose, c2)
        frac = float(self._inliers(corr, pose).sum() / max(len(pts), 1))
        ok = frac >= o.min_inlier_fraction and n_corr >= o.min_points
        sigma2 = max(chi / max(wsum, 1e-9), o.residual_floor**2)
        try:
            cov = o.covariance_scale * sigma2 * np.linalg.inv(h + 1e-9 * np.eye(3))
        except np.linalg.LinAlgError:
            cov, ok = np.eye(3), False
        return RegistrationResult(pose, self._degeneracy_aware(cov, h), frac, it, bool(ok))

    def _degeneracy_aware(self, cov: NDArray[np.float64], h: NDArray[np.float64]
                          ) -> NDArray[np.float64]:
        """Widen the covariance along a direction the scene barely constrains.

        In a corridor or along one long wall the Gauss-Newton Hessian is nearly singular in
        the along-wall direction, yet its inverse, from a few clutter points, still claims
        centimetres; the match then slides metres and the EKF would follow. Where the weaker
        translation eigenvalue is below ``degenerate_ratio`` of the stronger, that direction
        gets ``degenerate_sigma`` so the EKF keeps the motion model there.
        """
        o = self.options
        w, v = np.linalg.eigh(h[:2, :2])
        if w[1] <= 0 or w[0] >= o.degenerate_ratio * w[1]:
            return cov
        d = np.zeros(3)
        d[:2] = v[:, 0]
        return cov + o.degenerate_sigma**2 * np.outer(d, d)

    @staticmethod
    def _correspond(
        pts: NDArray[np.float64], ref: ReferenceCloud, pose: NDArray[np.float64], radius: float,
        far: float = 0.0,
    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Nearest reference point within ``radius`` of each transformed scan point:
        (scan points, their partners, partner normals, weight of the along-line row). Where
        ``far`` > 0, a scan point beyond it pairs point-to-point with a voxel no line reached."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        w = pts @ np.array([[c, s], [-s, c]]) + pose[:2]
        dist, j = ref.tree.query(w, distance_upper_bound=radius)
        v = dist < np.inf
        j = j[v]
        # a line partner constrains only across the line; a voxel whose line points disagree
        # in both directions; one that no line point reached has a zero normal: it counts as
        # an inlier and constrains nothing (docs/replay.md, "Corners and isolated returns")
        along = np.where(ref.is_line[j], 0.0, 1.0)
        normals = ref.normals[j]
        if far > 0:
            p = pts[v]
            lever = (p[:, 0] ** 2 + p[:, 1] ** 2 > far * far) & ~ref.is_line[j]
            normals = np.where(lever[:, None], _POINT_ROWS, normals)
        return pts[v], ref.points[j], normals, along

    @staticmethod
    def _rows(corr, pose):
        p, q, n, _ = corr
        c, s = np.cos(pose[2]), np.sin(pose[2])
        px, py = p[:, 0], p[:, 1]
        dx = pose[0] + c * px - s * py - q[:, 0]
        dy = pose[1] + s * px + c * py - q[:, 1]
        tx = -s * px - c * py  # derivative of the world point with respect to theta
        ty = c * px - s * py
        nx, ny = n[:, 0], n[:, 1]
        r1 = nx * dx + ny * dy
        r2 = nx * dy - ny * dx
        j1 = np.stack([nx, ny, nx * tx + ny * ty], axis=-1)
        j2 = np.stack([-ny, nx, nx * ty - ny * tx], axis=-1)
        return r1, r2, j1, j2

    def _normal_equations(self, corr, pose, c2):
        """Gauss-Newton normal equations with Cauchy weights; also the weighted chi-square
        and weight sum (for the residual variance)."""
        r1, r2, j1, j2 = self._rows(corr, pose)
        w1 = 1.0 / (1.0 + r1 * r1 / c2)
        w2 = corr[3] / (1.0 + r2 * r2 / c2)
        jw1, jw2 = j1 * w1[:, None], j2 * w2[:, None]
        h = jw1.T @ j1 + jw2.T @ j2
        g = jw1.T @ r1 + jw2.T @ r2
        chi = float(w1 @ (r1 * r1) + w2 @ (r2 * r2))
        return h, g, chi, float(w1.sum() + w2.sum())

    def _inliers(self, corr, pose) -> NDArray[np.bool_]:
        r1, r2, _, _ = self._rows(corr, pose)
        lim = 3 * self.options.robust_scale
        return (np.abs(r1) < lim) & (corr[3] * np.abs(r2) < lim)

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
