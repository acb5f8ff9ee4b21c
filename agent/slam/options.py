"""Options of the local SLAM front-end, one small dataclass per stage (Cartographer style).

The defaults are the one profile that serves every environment: the simulator's MAGIC-like
worlds and the real CARMEN logs alike. Nothing here is tuned to one log; the only differences a
deployment may need are sensor facts (field of view, range, whether GPS exists), and those the
front-end reads from the readings themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class RegistrationOptions:
    """Scan-to-submap registration: point-to-line ICP on a KD-tree of the submap's points."""

    scan_voxel: float = 0.05
    """Scan points are thinned to one per ``scan_voxel`` square (m) before matching."""
    max_scan_points: int = 300
    """At most this many scan points are matched (evenly subsampled after the voxel filter)."""
    reference_max_range: float = 30.0
    """Scan points up to this range (m) join the registration reference, beyond the grid's
    range: long lines across open yards pin the heading."""
    reference_voxel: float = 0.03
    """The submap's reference cloud keeps one mean point per ``reference_voxel`` square (m)."""
    rebuild_every: int = 3
    """Rebuild the reference KD-tree (and its normals) after this many integrated scans ..."""
    rebuild_distance: float = 0.3
    """... or as soon as the scans integrated since the last rebuild have moved this far (m)
    from where it was: the next scan then matches the newest scan's points, the ones that
    overlap it most. Keyframe logs register scans 0.5-2 m apart, and a reference three of them
    behind had bent their submaps (docs/replay.md, "A reference that keeps up"); at a raw
    log's 5-10 cm per scan three scans rarely add up to it."""
    normal_neighbours: int = 7
    """Beams (centred on a point) used to fit its line by local PCA."""
    normal_radius: float = 0.3
    """Only neighbours within this distance (m) of the point join its line fit, so depth
    discontinuities do not bend the normals."""
    max_line_thickness: float = 0.35
    """A neighbourhood whose spread across its line is over this fraction of the spread along
    it is no line: such reference points are matched point-to-point instead."""
    max_correspondence: float = 0.5
    """First ICP iteration pairs points up to this distance (m); it shrinks to ``min_...``."""
    min_correspondence: float = 0.15
    robust_scale: float = 0.03
    """Cauchy kernel scale (m): residuals well beyond it (moving things, clutter) weigh little."""
    max_iterations: int = 12
    steps_per_query: int = 2
    """Gauss-Newton steps per correspondence search (the KD-tree query is the dear part)."""
    converged_step: float = 1e-4
    """Stop once a Gauss-Newton step moves less than this (m, and rad)."""
    min_inlier_fraction: float = 0.3
    """A match with fewer scan points within ``3 * robust_scale`` of their line has failed."""
    min_points: int = 20
    covariance_scale: float = 1.0
    """The Gauss-Newton covariance treats every scan point as independent; neighbouring beams
    on one wall are not, so the covariance handed to the EKF is multiplied by this."""
    degenerate_ratio: float = 0.05
    """A match whose weaker translation direction has less than this fraction of the
    stronger one's information is degenerate along it (corridors, one long wall)."""
    degenerate_sigma: float = 0.5
    """Sigma (m) given to a match along its degenerate direction."""
    prior_search: bool = False
    """Before ICP, search a lattice of poses around the prior, as wide as the prior's own
    uncertainty (``prior_search_sigmas`` of the EKF's predicted covariance), whenever that is
    wider than ICP's basin (``min_correspondence`` across, ``prior_search_basin_deg`` in
    heading); ICP then starts from the best lattice pose as well as from the prior, and the
    result with more inliers wins. Meant for scans far apart (keyframe logs, a slow scanner,
    fast turns), where ICP from a prior degrees off settles in a wrong local minimum that passes
    its inlier test. Off by default (the simulator's odometry and gyro keep priors inside ICP's
    basin); the ``carmen`` replay profile turns it on (docs/replay.md, "Registration far
    apart")."""
    prior_search_sigmas: float = 3.0
    prior_search_basin_deg: float = 2.0
    prior_search_max_m: float = 1.0
    prior_search_max_deg: float = 20.0
    """Caps on the lattice's half-widths (m, deg): a prior worse than this is lost anyway."""
    prior_search_cell: float = 0.1
    """Finest lattice step in translation (m), the cell of the reference's likelihood raster
    and its Gaussian's sigma: ICP's basin (``min_correspondence``) covers half a step."""
    prior_search_step_deg: float = 0.5
    prior_search_points: int = 150
    """Scan points scored per lattice pose (evenly subsampled)."""
    far_range: float = 5.0
    """In a scan registered far from the previous one (more than ``rebuild_distance`` from it:
    keyframe logs, a slow scanner), returns beyond this range (m) of the sensor join the
    reference even where they are isolated, and scan points beyond it of the robot pair
    point-to-point with reference voxels that no line reached. Far returns are the long lever
    on the heading that point-to-line, reading a few metres of overlapping wall, lacks
    (docs/replay.md, "Far returns as partners"); with scans a few centimetres apart the
    reference already covers what they see, and their far returns, piled up, only add noise,
    so nothing changes there."""
    residual_floor: float = 0.01
    """Lower bound on the per-point residual sigma (m) used for the match's covariance, which
    keeps the EKF from trusting a single match beyond what 10 cm submaps can hold."""


@dataclass(frozen=True, slots=True)
class EkfOptions:
    """EKF on the pose inside the current submap, with the tilt-driven motion-model switch."""

    odom_trans_noise: float = 0.10
    """Odometry translation sigma per metre travelled (fraction), normal model.

    Deliberately wider than a calibrated wheel model: the registration result is fused with
    the prediction, so whatever weight the wheels keep lets their *systematic* error (a wrong
    wheel base or tyre radius, which no white-noise model captures) leak into every scan's
    pose. On the Intel log (odometry heading biased by -0.7 deg/s) the old 0.05 / 0.02 / 0.05
    kept about a tenth of that bias: the chain drifted 15 deg in 400 s and loop closure could
    not recover. Rotation three times and translation two times wider remove most of it
    (docs/frontend.md) at a small cost on the simulator's unbiased odometry."""
    odom_rot_noise: float = 0.06
    """Odometry rotation sigma per metre travelled (rad/m), normal model (see above)."""
    odom_rot_per_rad: float = 0.15
    """Odometry rotation sigma per radian turned (fraction; see above)."""
    gyro_noise: float = 0.005
    """Integrated gyro sigma per radian turned (fraction); the gyro also adds
    ``gyro_noise_per_s`` (rad/sqrt(s)) of drift."""
    gyro_noise_per_s: float = 0.002
    slip_tilt: float = 0.087
    """|roll| or |pitch| above this (rad, 5 deg) means ramps or rough ground: switch to the
    model that trusts registration (wheel slip)."""
    slip_trans_factor: float = 10.0
    """In the slip model the odometry translation noise is multiplied by this factor."""
    min_process_noise: float = 1e-4
    """Sigma (m, rad) added to every prediction so the filter never becomes singular."""
    registration_gate: float = 25.0
    """Mahalanobis chi-square (3 dof) above which a registration result contradicts the motion
    model and is rejected; in the slip model the gate is ``slip_gate_factor`` wider."""
    slip_gate_factor: float = 4.0
    gate_floor_m: float = 0.05
    gate_floor_rad: float = 0.05
    """Innovations smaller than these are always accepted: the gate is for false matches
    (jumps), not for the centimetres by which a per-scan odometry noise model is optimistic."""
    max_consecutive_rejects: int = 5
    """After this many rejected matches in a row the filter follows the matcher again."""


@dataclass(frozen=True, slots=True)
class OdometryOffsetOptions:
    """Odometry re-stamped by an offset found from the scans (``agent.slam.odometry_offset``,
    docs/replay.md, "Odometry on another clock")."""

    enabled: bool = False
    """Off by default (the simulator's clocks agree); the ``carmen`` replay profile turns it
    on."""
    max_offset_s: float = 0.5
    """Candidates from minus to plus this (s) ..."""
    step_s: float = 0.005
    """... in steps of this (s)."""
    window_scans: int = 500
    """The latest this many scans are compared ..."""
    every_scans: int = 100
    """... every this many scans ..."""
    min_scans: int = 100
    """... once at least this many consecutive pairs have a laser turn."""
    decisive_ratio: float = 0.7
    """A candidate replaces the offset in use only where its mean residual is at most this
    fraction of the one in use: where the robot hardly turned, or where two odometry streams
    on two clocks blur every candidate, none is clearly better and nothing changes."""
    residual_clip_deg: float = 3.0
    """A pair's turn residual counts at most this much (a scan whose histogram matched the
    wrong way)."""
    histogram_bins: int = 720
    """Bins of the wall-direction histogram (0.5 deg)."""
    max_turn_deg: float = 45.0
    """Turns between consecutive scans searched up to this much either way."""
    max_range: float = 30.0
    """Returns further than this (m) are left out of the histogram."""
    neighbour_gap_m: float = 0.3
    """A return is on a wall where its neighbours in beam order are closer than this (m) ...
    """
    max_bend_deg: float = 10.0
    """... and the two steps to them bend by at most this much."""
    min_line_points: int = 20
    """A scan with fewer valid returns, or returns on walls, has no turn."""


@dataclass(frozen=True, slots=True)
class GridOptions:
    """The 10 cm log-odds grid of a submap."""

    resolution: float = 0.10
    max_range: float = 15.0
    """Laser returns and free space beyond this range (m) are not integrated: far cells are
    poorly localised and cost bandwidth (the paper's submaps are about 25 m x 25 m; 15 m plus
    the 4 m of travel keeps a submap small on the wire: docs/choices.md)."""
    missing_data_ray_length: float = 15.0
    """A beam that returned nothing (no echo: nothing within range, or glass, a dark or
    specular surface) frees this many metres (m, at most ``max_range``) and never marks an
    obstacle (Cartographer's ``missing_data_ray_length``). The default trusts the sensor up to
    the grid's range, as the simulator's ideal laser deserves; real scanners get less
    (``agent.replay.profile``)."""
    hit_log_odds: float = 0.85
    miss_log_odds: float = -0.4
    min_log_odds: float = -2.0
    max_log_odds: float = 3.5
    free_stop: float = 0.15
    """Free-space rays stop this far (m) before the hit, so grazing beams do not erase walls."""
    min_hit_ratio: float = 0.3
    """A cell counts as occupied only while hits / (hits + misses) is at least this: a moving
    thing that was seen once and then seen through many times leaves no obstacle."""
    occupied_log_odds: float = 0.5
    free_log_odds: float = -0.5
    """Render: above ``occupied_log_odds`` (and hit ratio) -> 255, below ``free_log_odds`` -> 0,
    anything else observed or not -> 128. Three levels keep the zstd payload small."""
    crop_margin: int = 1
    """Cells kept around the observed bounding box when rendering."""
    slope_max: float = 0.6
    """Terrain slope (rad, ~35 deg) that maps to the full vertical cost 255."""


@dataclass(frozen=True, slots=True)
class GpsOptions:
    """Which GPS / compass readings become ground-truth priors."""

    max_hdop: float = 1.5
    min_satellites: int = 8
    sigma_per_hdop: float = 2.0
    """Position sigma (m) per unit of HDOP."""
    compass_sigma: float = 0.17
    """Compass heading sigma (rad, ~10 deg)."""
    max_compass_age: float = 1.0
    """A compass reading older than this (s) at the fix is not used."""
    gate_chi2: float = 9.21
    """Chi-square gate (2 dof, 99 %) on the position innovation against the filter."""
    heading_gate_chi2: float = 6.63
    """Chi-square gate (1 dof, 99 %) on the heading innovation."""
    drift_per_metre: float = 0.05
    """Growth of the alignment's position sigma per metre travelled (m/m) and heading sigma
    (rad/m), because the chain of submaps drifts between fixes."""
    init_fixes: int = 3
    """Fixes needed, mutually consistent, before the first prior is emitted."""


@dataclass(frozen=True, slots=True)
class LocalSlamOptions:
    """Everything the front-end can be told; the defaults are the one shared profile."""

    close_distance: float = 4.0
    """Close the submap after this much travel (m) from its origin along the path."""
    close_rotation: float = 6.3
    """... or after this much accumulated rotation (rad): spinning on the spot smears a grid."""
    update_period: float = 5.0
    """Emit a SubmapUpdated with the grid every this many seconds while a submap is open."""
    carry_over_radius: float = 30.0
    """When a submap opens, the previous reference points within this radius (m) seed its
    registration so that the first scans have something to match."""
    constraint_sigma_floor: tuple[float, float] = (0.01, 0.005)
    """Sigmas (m, rad) added to the EKF covariance before it becomes an odometry constraint's
    information: scan matching inside a 10 cm grid is not better than this, and an
    overconfident chain would fight every loop closure."""
    max_odometry_extrapolation: float = 0.3
    """A scan up to this long (s) after the last odometry reading is predicted to its own stamp
    with the odometry's last velocity; older gaps are left to registration."""
    velocity_baseline: float = 0.1
    """That velocity is measured between the newest odometry reading and one at least this much
    older (s). Two readings a fraction of a millisecond apart give no velocity: a robot with two
    odometry sources, or jittered stamps (the Intel log's ODOM and FLASER poses 0.2 ms apart
    differ by centimetres: hundreds of m/s), would extrapolate a scan's prior metres away
    (docs/frontend.md, "Extrapolating to a scan's stamp")."""
    mover_timeout: float = 0.5
    """KnownMovers older than this (s) no longer mask scans."""
    registration: RegistrationOptions = field(default_factory=RegistrationOptions)
    ekf: EkfOptions = field(default_factory=EkfOptions)
    grid: GridOptions = field(default_factory=GridOptions)
    gps: GpsOptions = field(default_factory=GpsOptions)
