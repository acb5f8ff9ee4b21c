"""A scenario: a world, its road map, the fleet's robots with their routes, movers and datum.

``WorldBuilder`` is the small authoring vocabulary the scenario modules use (walls with door
gaps, rooms, boxes, posts, terrain, zones); it produces a :class:`~agent.sim.world.World`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.sim.movers import Mover
from agent.sim.raycast import point_segment_distance
from agent.sim.routes import DriveOptions, Roadmap, Trajectory
from agent.sim.world import InterferenceZone, Ramp, RoughPatch, World

DOOR = 0.9
"""A doorway's clear width (m), as in the MAGIC buildings."""


@dataclass
class RobotSpec:
    """One robot: its name, the road-map nodes it visits, and when it leaves."""

    name: str
    visits: list[str]
    start_delay: float = 0.0
    speed_scale: float = 1.0
    start_heading: float | None = None


@dataclass
class Scenario:
    name: str
    description: str
    world: World
    roadmap: Roadmap
    robots: list[RobotSpec]
    movers: list[Mover]
    datum: tuple[float, float]
    """UTM easting and northing (m) of the world origin: GPS readings are datum + position."""
    utm_zone: str = "54H"
    drive: DriveOptions = field(default_factory=DriveOptions)
    seed: int = 0
    trajectories: dict[str, Trajectory] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.trajectories:
            for spec in self.robots:
                wp = self.roadmap.path(spec.visits)
                heading = spec.start_heading
                if heading is None:
                    d = wp[1] - wp[0] if len(wp) > 1 else np.array([1.0, 0.0])
                    heading = float(np.arctan2(d[1], d[0]))
                self.trajectories[spec.name] = Trajectory.drive(
                    wp, heading, self.drive, start_time=spec.start_delay,
                    speed_scale=spec.speed_scale)

    @property
    def robot_names(self) -> list[str]:
        return [r.name for r in self.robots]

    @property
    def duration(self) -> float:
        """Seconds until the last robot finishes its route (the default run length)."""
        return max(t.end_time for t in self.trajectories.values())


class WorldBuilder:
    """Collects wall segments and terrain, then builds the World (rasters included)."""

    def __init__(self, width: float, height: float, seed: int = 0) -> None:
        self.width, self.height, self.seed = width, height, seed
        self.segments: list[tuple[float, float, float, float]] = []
        self.indoor: list[NDArray] = []
        self.ramps: list[Ramp] = []
        self.rough: list[RoughPatch] = []
        self.interference: list[InterferenceZone] = []
        self.keep_out = np.zeros((0, 4))
        """Road-map legs that randomly placed clutter must stay clear of."""

    def clear(self, segments: NDArray, margin: float) -> bool:
        """True if every point of ``segments`` (K, 4) is at least ``margin`` from every
        keep-out leg and inside the world."""
        seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
        length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
        steps = np.maximum(np.ceil(length / 0.1).astype(np.int64), 1) + 1
        owner = np.repeat(np.arange(len(seg)), steps)
        start = np.cumsum(steps) - steps
        t = (np.arange(steps.sum()) - start[owner]) / (steps[owner] - 1)
        pts = seg[owner, :2] + t[:, None] * (seg[owner, 2:] - seg[owner, :2])
        if np.any(pts < 0.5) or np.any(pts[:, 0] > self.width - 0.5) \
                or np.any(pts[:, 1] > self.height - 0.5):
            return False
        if len(self.keep_out) == 0:
            return True
        # Only legs whose bounding box comes within the margin can be too close.
        legs = self.keep_out
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        near = ((np.minimum(legs[:, 0], legs[:, 2]) <= hi[0])
                & (np.maximum(legs[:, 0], legs[:, 2]) >= lo[0])
                & (np.minimum(legs[:, 1], legs[:, 3]) <= hi[1])
                & (np.maximum(legs[:, 1], legs[:, 3]) >= lo[1]))
        if not near.any():
            return True
        d = point_segment_distance(pts[:, None, :], legs[near][None, :, :])
        return bool(d.min() >= margin)

    def box_if_clear(self, cx: float, cy: float, length: float, width: float,
                     angle: float = 0.0, margin: float = 1.0) -> bool:
        """Add a box only where it keeps ``margin`` from the road map; returns whether it did."""
        before = len(self.segments)
        self.box(cx, cy, length, width, angle)
        if self.clear(np.array(self.segments[before:]), margin):
            return True
        del self.segments[before:]
        return False

    def wall_if_clear(self, x0: float, y0: float, x1: float, y1: float,
                      margin: float = 1.0) -> bool:
        if self.clear(np.array([[x0, y0, x1, y1]]), margin):
            self.segments.append((x0, y0, x1, y1))
            return True
        return False

    def wall(self, x0: float, y0: float, x1: float, y1: float,
             gaps: list[tuple[float, float]] = ()) -> None:
        """A straight wall with door gaps given as (distance of the gap centre from the start,
        width)."""
        length = float(np.hypot(x1 - x0, y1 - y0))
        cuts = sorted((c - w / 2.0, c + w / 2.0) for c, w in gaps)
        pos = 0.0
        pieces = []
        for a, b in cuts:
            if a > pos:
                pieces.append((pos, a))
            pos = max(pos, b)
        if pos < length:
            pieces.append((pos, length))
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        for a, b in pieces:
            if b - a > 1e-6:
                self.segments.append((x0 + ux * a, y0 + uy * a, x0 + ux * b, y0 + uy * b))

    def rect(self, x0: float, y0: float, x1: float, y1: float,
             doors: dict[str, list[tuple[float, float]]] | None = None,
             indoor: bool = False) -> None:
        """A rectangular enclosure; ``doors`` maps a side (``s``, ``e``, ``n``, ``w``) to
        (absolute coordinate of the door centre along that side, width) pairs."""
        doors = doors or {}
        self.wall(x0, y0, x1, y0, [(c - x0, w) for c, w in doors.get("s", [])])
        self.wall(x1, y0, x1, y1, [(c - y0, w) for c, w in doors.get("e", [])])
        self.wall(x0, y1, x1, y1, [(c - x0, w) for c, w in doors.get("n", [])])
        self.wall(x0, y0, x0, y1, [(c - y0, w) for c, w in doors.get("w", [])])
        if indoor:
            self.indoor.append(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))

    def box(self, cx: float, cy: float, length: float, width: float, angle: float = 0.0) -> None:
        """A closed rectangle (vehicle, container, table, post)."""
        hl, hw = length / 2.0, width / 2.0
        c, s = np.cos(angle), np.sin(angle)
        pts = [(cx + c * x - s * y, cy + s * x + c * y)
               for x, y in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]
        for a, b in zip(pts, pts[1:] + pts[:1], strict=True):
            self.segments.append((*a, *b))

    def post(self, cx: float, cy: float, size: float = 0.3) -> None:
        self.box(cx, cy, size, size)

    def ramp(self, x0: float, y0: float, x1: float, y1: float, height: float,
             axis: int = 0) -> None:
        self.ramps.append(Ramp(x0, y0, x1, y1, height, axis))

    def rough_ground(self, x0: float, y0: float, x1: float, y1: float,
                     amplitude: float = 0.08) -> None:
        self.rough.append(RoughPatch(x0, y0, x1, y1, amplitude))

    def magnetic(self, x: float, y: float, radius: float, deflection_deg: float) -> None:
        self.interference.append(InterferenceZone(x, y, radius, float(np.deg2rad(deflection_deg))))

    def build(self) -> World:
        return World(width=self.width, height=self.height,
                     segments=np.array(self.segments, dtype=np.float64).reshape(-1, 4),
                     indoor=self.indoor, ramps=self.ramps, rough=self.rough,
                     interference=self.interference, seed=self.seed).build()
