"""Exploration routes: a road map of known-clear straight legs, and trajectories along it.

A scenario's author (the scenario module) places road-map nodes where a 50 cm robot fits (room
centres, points 1 m either side of each doorway, yard corners) and joins them with straight legs
that clear every wall; a robot's route is a list of nodes to visit, expanded with shortest paths
on that graph. Robots drive like the skid-steer MAGIC UGVs: straight legs at cruise speed, turning
on the spot at the nodes, with pauses. The true pose at any stamp is interpolated from a dense
table, so every sensor samples one consistent ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from agent.geometry import wrap_angle


@dataclass
class Roadmap:
    """Named points and the clear straight legs between them."""

    nodes: dict[str, tuple[float, float]] = field(default_factory=dict)
    edges: list[tuple[str, str]] = field(default_factory=list)

    def node(self, name: str, x: float, y: float) -> str:
        if name in self.nodes:
            raise ValueError(f"road-map node {name!r} defined twice")
        self.nodes[name] = (float(x), float(y))
        return name

    def edge(self, *names: str) -> None:
        """Join consecutive names with legs (a chain)."""
        for a, b in zip(names, names[1:], strict=False):
            for n in (a, b):
                if n not in self.nodes:
                    raise ValueError(f"road-map edge uses unknown node {n!r}")
            self.edges.append((a, b))

    def legs(self) -> NDArray[np.float64]:
        """All legs as segments ``(E, 4)`` (for clearance checks)."""
        return np.array([[*self.nodes[a], *self.nodes[b]] for a, b in self.edges]).reshape(-1, 4)

    def path(self, visits: list[str]) -> NDArray[np.float64]:
        """Waypoints ``(K, 2)`` visiting ``visits`` in order along shortest road-map paths."""
        names = list(self.nodes)
        index = {n: i for i, n in enumerate(names)}
        for v in visits:
            if v not in index:
                raise ValueError(f"route visits unknown road-map node {v!r}")
        xy = np.array([self.nodes[n] for n in names])
        i = np.array([index[a] for a, _ in self.edges])
        j = np.array([index[b] for _, b in self.edges])
        w = np.hypot(*(xy[i] - xy[j]).T)
        graph = csr_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(len(xy),) * 2)
        sources = sorted({index[v] for v in visits})
        dist, pred = shortest_path(graph, directed=False, indices=sources,
                                   return_predecessors=True)
        row = {s: k for k, s in enumerate(sources)}
        out = [index[visits[0]]]
        for a, b in zip(visits, visits[1:], strict=False):
            ia, ib = index[a], index[b]
            if not np.isfinite(dist[row[ia], ib]):
                raise ValueError(f"road map has no path from {a!r} to {b!r}")
            chain = [ib]
            while chain[-1] != ia:
                chain.append(pred[row[ia], chain[-1]])
            out.extend(reversed(chain[:-1]))
        return xy[out]


@dataclass(frozen=True)
class DriveOptions:
    """How a robot drives its route."""

    speed: float = 1.0          # cruise speed (m/s)
    turn_rate: float = 0.8      # on-the-spot turn rate (rad/s)
    pause: float = 0.5          # stop (s) after each turn, like a cautious operator
    table_rate: float = 50.0    # Hz of the dense ground-truth table


class Trajectory:
    """The true pose of one robot over time (fleet frame), interpolated from a dense table."""

    def __init__(self, stamps: NDArray, poses: NDArray) -> None:
        self.stamps = np.ascontiguousarray(stamps, dtype=np.float64)
        self.poses = np.asarray(poses, dtype=np.float64)
        # Contiguous columns: np.interp copies strided inputs on every call.
        self._x = np.ascontiguousarray(self.poses[:, 0])
        self._y = np.ascontiguousarray(self.poses[:, 1])
        self._unwrapped = np.unwrap(self.poses[:, 2])
        dt = np.diff(self.stamps)
        self._speed = np.hypot(np.diff(self._x), np.diff(self._y)) / dt
        self._yaw_rate = np.diff(self._unwrapped) / dt

    @classmethod
    def drive(cls, waypoints: NDArray, start_heading: float, options: DriveOptions,
              start_time: float = 0.0, speed_scale: float = 1.0) -> Trajectory:
        """Straight legs between waypoints, on-the-spot turns at each, then rest forever."""
        wp = np.asarray(waypoints, dtype=np.float64)
        v = options.speed * speed_scale
        # Knots: (time, x, y, heading) with headings unwrapped so interpolation turns the short way.
        t, heading = start_time, float(start_heading)
        knots = [(t, wp[0, 0], wp[0, 1], heading)]
        for a, b in zip(wp, wp[1:], strict=False):
            d = b - a
            length = float(np.hypot(*d))
            if length < 1e-6:
                continue
            target = np.arctan2(d[1], d[0])
            turn = float(wrap_angle(target - heading))
            if abs(turn) > 1e-3:
                t += abs(turn) / options.turn_rate
                heading += turn
                knots.append((t, a[0], a[1], heading))
                t += options.pause
                knots.append((t, a[0], a[1], heading))
            t += length / v
            knots.append((t, b[0], b[1], heading))
        k = np.array(knots)
        dense_t = np.arange(start_time, k[-1, 0] + 1.0 / options.table_rate,
                            1.0 / options.table_rate)
        poses = np.stack([np.interp(dense_t, k[:, 0], k[:, i]) for i in (1, 2, 3)], axis=-1)
        poses[:, 2] = wrap_angle(poses[:, 2])
        return cls(dense_t, poses)

    @property
    def end_time(self) -> float:
        return float(self.stamps[-1])

    def pose_at(self, stamps: NDArray | float) -> NDArray[np.float64]:
        """True poses ``(..., 3)`` at any stamps; before the start and after the end the robot
        stands still."""
        t = np.asarray(stamps, dtype=np.float64)
        x = np.interp(t, self.stamps, self._x)
        y = np.interp(t, self.stamps, self._y)
        th = wrap_angle(np.interp(t, self.stamps, self._unwrapped))
        return np.stack([x, y, th], axis=-1)

    def velocity_at(self, stamps: NDArray) -> tuple[NDArray, NDArray]:
        """Forward speed (m/s) and yaw rate (rad/s) at stamps, from the table's finite
        differences (the IMU's truth)."""
        t = np.asarray(stamps, dtype=np.float64)
        if len(self._speed) == 0:
            return np.zeros(t.shape), np.zeros(t.shape)
        i = np.clip(np.searchsorted(self.stamps, t, side="right") - 1, 0, len(self._speed) - 1)
        moving = (t >= self.stamps[0]) & (t < self.stamps[-1])
        return np.where(moving, self._speed[i], 0.0), np.where(moving, self._yaw_rate[i], 0.0)
