"""Parameter profiles for replaying recorded logs.

A profile holds only what differs because the *sensor* differs from the simulated MAGIC robots
(a 180 deg scanner without GPS or IMU, indoor ranges): never a value tuned to one log. The same
``carmen`` profile replays every CARMEN log (Intel, ACES and any other), as the paper kept its
parameters fixed between environments.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from agent.mapbuilder.matcher import CandidateOptions, MatcherOptions, ValidationOptions
from agent.mapbuilder.matcher.options import SearchWindow
from agent.mapbuilder.matcher.window import UncertaintyWindowOptions
from agent.slam import LocalSlamOptions
from agent.slam.odometry_offset import OdometryRestamper
from agent.slam.options import OdometryOffsetOptions


@dataclass(frozen=True)
class GlobalSearchOptions:
    """Joining robots that start in unknown frames: a wide search for submaps of a robot that
    is not yet connected to the others."""

    window: SearchWindow = field(default_factory=lambda: SearchWindow(
        half_x_m=12.0, half_y_m=12.0, half_theta_deg=180.0, angles=48))
    tries_per_submap: int = 6
    """Targets from other components tried for each newly closed submap of an unjoined robot."""
    min_score: float = 0.07
    """As for local matching; what guards against look-alikes is the agreement of two matches."""
    agree_m: float = 0.5
    agree_deg: float = 3.0
    """Two global matches (different source submaps) must imply the same alignment within these
    bounds before two components are joined: one look-alike cannot merge two maps."""
    max_conflict: float = 0.2
    """... and under that alignment the source robot's recent submaps may put at most this
    fraction of their walls on cells the other component saw free (``consistency.overlay``;
    correct matches on ACES: median 0.05, p90 0.12 per pair; look-alikes 0.3-0.5). Two
    neighbouring source submaps see the same corridor, so their agreement alone is not
    independent evidence."""
    conflict_sources: int = 3
    """Recent closed submaps of the source robot checked (the source and its predecessors),
    each against its most overlapping target submaps (``conflict_targets``). Few: the source
    robot's own chain is not loop-closed yet, and 30 m back its drift alone puts walls 0.5 m
    off (ACES: the true join r1 0 -> r2 19 scored 0.05-0.24 on r2's last three submaps and
    0.5-0.8 on the five before them; with 8, ACES --robots 3 was never joined). This count
    checks confirmed large loop corrections; joins use ``join_sources``."""
    join_sources: int = 5
    """The same check for a join of two robots pools over the source robot's last this many
    closed submaps, and a join waits until the source robot has closed as many, so the check
    always pools over the full count: a robot's first submaps see one place, and a look-alike
    of it fits them all (Seattle in 3 robots: joined 90 deg and 8-10 m off on its second
    submap, with a pair summing 0.81). A join moves a whole robot's map and is never
    undone, and on 3-robot splits three submaps let a
    look-alike through that five do not (Intel-corrected: r3 joined 90 deg and ~20 m off on a
    pair summing 0.79; docs/replay.md, "Joins that need more evidence"). Large loop
    corrections within one robot keep ``conflict_sources`` (five not measured there)."""
    conflict_targets: int = 3
    min_observed: int = 200
    """Fewer wall cells than this landing on observed target cells: too little overlap to
    judge, and the join waits for more."""
    max_pending: int = 256
    """Global matches held for a mate (``JoinGate``; the oldest is dropped first)."""
    min_join_evidence: float = 0.3
    """Agreeing matches join two robots only when their scores sum to at least this
    (``JoinOptions.min_evidence``); weaker pairs wait for another agreeing match. A join moves a
    whole robot's map and is never undone: on 3-robot splits of the development set (raw Intel
    and ACES; six corrected environments at ``moderate``, seed 0) every right join's pair
    summed 0.40-1.22, the one wrong join that passed the free-space check (raw ACES, a 180 deg
    look-alike 44 m away) 0.25
    (docs/replay.md, "Joins that need more evidence")."""


@dataclass(frozen=True)
class ReplayProfile:
    name: str
    slam: LocalSlamOptions = field(default_factory=LocalSlamOptions)
    odometry_offset: OdometryOffsetOptions = field(default_factory=OdometryOffsetOptions)
    """Odometry re-stamped by an offset found from the scans before the front-end."""
    matcher: MatcherOptions = field(default_factory=MatcherOptions)
    validation: ValidationOptions = field(default_factory=ValidationOptions)
    candidates: CandidateOptions = field(default_factory=CandidateOptions)
    global_search: GlobalSearchOptions = field(default_factory=GlobalSearchOptions)
    loop_prior: str = "flat"
    """Prior handed to the matcher for loop closures within a component: ``"flat"`` centres the
    search window on the current estimate and lets the correlation alone pick the pose;
    ``"graph"`` uses the graph's relative pose and covariance (path search or optimiser).
    Flat, because the graph's covariance only knows the constraints' own (white) noise: after
    a few hundred metres of real odometry the estimate is degrees off while the covariance
    claims a fraction of one, and the posterior then sits on the drifted estimate (Intel: most
    accepted closures were within 1 deg of a prior that was 5-20 deg wrong). The window, the
    score threshold, the ambiguity check and the validator guard against wrong matches."""
    confirm_beyond_m: float = 0.5
    confirm_beyond_deg: float = 3.0
    """A loop closure that would move the source by more than these from its current estimate
    is held until a second match, from another source submap, implies the same correction
    (within ``global_search.agree_m`` / ``agree_deg``): the front-end drifts centimetres between
    revisits, so a large correction is either real drift seen from several submaps in a row,
    or a look-alike (ACES: a corridor 8 m away) that one source alone cannot tell apart."""
    check_large_corrections: bool = True
    """A confirmed large correction must also pass the joins' pooled free-space check
    (``GlobalSearchOptions.max_conflict`` over the source's last ``conflict_sources`` submaps):
    two neighbouring source submaps see the same corridor, so their agreement alone does not
    tell a look-alike from real drift (ACES: two sources agreed on a corridor 3.4 m along)."""
    local_max_conflict: float | None = None
    """If set, a loop-closure proposal whose source puts more than this fraction of its walls
    on the target's free space (``consistency.overlay``) is rejected. Off: one pair is a noisy
    sample (correct closures: median 0.05, p90 0.12, max 0.25; wrong ones median 0.32), and at
    0.3 it cost ACES more good closures than bad (0.046 -> 0.053 m; Intel 0.033 -> 0.032 m).
    Joins use the pooled check of ``GlobalSearchOptions.max_conflict`` instead."""
    match_robust: str | None = "huber"
    """Kernel on match constraints (the validator already rejects gross errors)."""
    max_local_tries: int = 4
    """Candidates matched per closed submap (most overlapping first): bounds the time a
    revisited area costs; the rest are near-duplicates of the constraints already found."""
    near_seq: int = 8
    """Same-robot targets within this many submaps of the source (about 30 m of travel) are
    tried only after the distant ones: they overlap most but the odometry chain already ties
    them, while a revisit after a loop is what corrects the drift."""
    loop_window: UncertaintyWindowOptions | None = None
    """If set, a loop closure to a submap beyond ``near_seq`` searches a window widened to the
    graph's uncertainty of the relative pose (``matcher.window.uncertainty_window``): after a
    long excursion the revisit lies metres outside the fixed window. ``None``: the fixed one."""
    covered_neighbours: int = 2
    """After a match to target T, T's neighbours within this many submaps are skipped for the
    same source (they would add nearly the same information)."""
    map_resolution: float = 0.05
    """Output map cell (m)."""
    description: str = ""

    def restamper(self) -> OdometryRestamper | None:
        """A new re-stamper for one robot's readings, where ``odometry_offset`` is enabled."""
        if not self.odometry_offset.enabled:
            return None
        return OdometryRestamper(self.odometry_offset)


REAL_CHAIN_SIGMA_FLOOR = (0.05, 0.005)
"""Sigma floor (m, rad) of the odometry constraint between consecutive submaps of a real robot.
The simulator's sensors are calibrated exactly, and its front-end's 4 m-mark error is about
3 mm, so the default floor is 1 cm. Real ones are not: on ACES the laser's motion is about 5 %
shorter than the ground-truth relations' (every front-end and scan matcher we tried, and the
raw odometry, agree on it), 20 cm per 4 m submap, and a 1 cm chain holds loop closures 30 cm
from where they belong. 5 cm is an allowance for an uncalibrated sensor, not a fit to a log:
it is the same for every real log, about the median step error the front-end makes on the
corrected logs (`bench keyframes`: 4.5 cm and 0.35 deg per submap step), and on the whole
development set 2 cm and 10 cm were no better (docs/replay.md, "The chain's sigma floor")."""


REAL_REGISTRATION_GATE = math.inf
"""The front-end's EKF gate (``EkfOptions.registration_gate``) is off for real robots: it
rejects a registration that contradicts the wheel model's prediction, and a real robot's
prediction at a scan is not good enough to judge. Its stamps are not synchronised with the
laser's (ACES: each laser message carries a copy of the latest odometry pose, 0.05-0.18 s
older than the scan), and turning on the spot its wheels slip: in fast spins the prediction is
4-6 deg and 5-13 cm off while the registration is right. Checked against the relations: with
the gate, 268 of ACES' 7374 registrations were rejected and the fast turns (20-60 deg in under
a second) had 2.3 deg of error (0.63 deg with the gate off); on Intel, whose odometry heading
drifts -0.7 deg/s, the rejections left that drift in the chain (front-end alone 1.76 m /
11.2 deg -> 0.25 m / 0.96 deg). False registrations are still caught by the inlier test; on
the simulator (exact stamps, gyro) the gate off changes the front-end's figures within noise."""


REAL_MISSING_DATA_RAY_LENGTH = 5.0
"""What a no-return beam of a real scanner frees (m; ``GridOptions.missing_data_ray_length``,
simulator 15 m): a SICK says nothing also through glass, off dark or specular surfaces and at
grazing angles, so its no-returns are missing data, not proof of free space; 15 m painted a halo
of free space outside the walls (docs/replay.md, "Missing data")."""


REAL_PRIOR_SEARCH = True
"""Real robots' scans are registered with the lattice search over the prior's uncertainty
(``RegistrationOptions.prior_search``; the simulator's calibrated odometry and gyro never open
it): a real robot turns fast on slipping wheels, a slow scanner or a keyframe log puts scans
0.5-2 m and tens of degrees apart, and from a prior degrees off ICP settles short of the right
heading. Chosen on the whole development set, both noise levels, two seeds each, and the raw
Intel and ACES logs (docs/replay.md, "Registration far apart"), not on one log."""


REAL_LOOP_WINDOW = UncertaintyWindowOptions()
"""Loop closures of real robots search 3 sigmas of the graph's relative uncertainty (at least
the matcher's +-5 m / +-30 deg, at most the global search's +-12 m and +-60 deg, 7.5 deg steps):
after a long excursion a real robot's drift puts the revisit metres outside the fixed window
(Freiburg campus, seed 0: 7-11 m and 4 deg at its first return, every try there failed). The
graph's covariance is no better than a factor of a few either way (campus: drift 0.2-0.7 sigma;
Infinite Corridor: 1-3 sigma), hence the cap. Chosen on the whole corrected set, three seeds
at `moderate` and two at `hard`, and the raw Intel and ACES logs (docs/replay.md, "Loops after a
long excursion"), not on one log."""


def _carmen() -> ReplayProfile:
    slam = LocalSlamOptions()
    return ReplayProfile(
        name="carmen",
        loop_window=REAL_LOOP_WINDOW,
        odometry_offset=OdometryOffsetOptions(enabled=True),
        slam=dataclasses.replace(
            slam, constraint_sigma_floor=REAL_CHAIN_SIGMA_FLOOR,
            ekf=dataclasses.replace(slam.ekf, registration_gate=REAL_REGISTRATION_GATE),
            registration=dataclasses.replace(slam.registration,
                                             prior_search=REAL_PRIOR_SEARCH),
            grid=dataclasses.replace(slam.grid,
                                     missing_data_ray_length=REAL_MISSING_DATA_RAY_LENGTH)),
        description="CARMEN laser logs: 180 deg scanner, wheel odometry, no IMU, no GPS, "
                    "uncalibrated (5 cm chain floor, no EKF gate on registration, lattice "
                    "search over the prior's uncertainty, loop windows over the graph's, "
                    "odometry re-stamped by the offset its turns show against the laser's); "
                    "front-end and matcher defaults "
                    "otherwise",
    )


def _default() -> ReplayProfile:
    return ReplayProfile(name="default", description="every stage's defaults (simulator)")


PROFILES = {"carmen": _carmen, "default": _default}


def _check(profile: ReplayProfile) -> ReplayProfile:
    if profile.loop_prior not in ("flat", "graph"):
        raise ValueError(f"replay profile {profile.name!r}: loop_prior must be 'flat' or "
                         f"'graph', got {profile.loop_prior!r}")
    return profile


def load_profile(name: str) -> ReplayProfile:
    """The named profile; raises ValueError listing the known names."""
    try:
        return _check(PROFILES[name]())
    except KeyError:
        raise ValueError(f"unknown replay profile {name!r}; known: {', '.join(sorted(PROFILES))}"
                         ) from None
