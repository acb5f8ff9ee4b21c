"""A recorded ``urban500`` fleet for ``bench scale``: what a GCS receives from N robots over T
minutes of robot time, as the envelopes their stores would hold, in stamp order.

Recording is seeded and cached (``runs/scale/fleet-<hash>/``, never committed): the hash covers
the options and this module's source, so a changed recorder records afresh and an unchanged one
is read back in seconds. What each robot contributes (docs/benchmarks.md, "bench scale"):

- **submap grids**: the robot drives a seeded random tour of the urban500 street grid (skid-steer
  legs at ``speed_mps``, turns on the spot); a submap closes after 4 m of travel (the front-end's
  rule) or ``max_submap_s``, its cells ray-cast from the true poses at its open, middle and
  close (271 beams, 270 degrees, 20 m) into the front-end's trinary grid, cropped to what was
  seen. The front-end itself (scan registration, EKF) is not run: it runs on each robot's own
  computer and is not what a GCS pays for; its cost and accuracy are ``bench frontend``'s.
- **odometry** between consecutive submaps: the true relative pose plus noise (2 cm, 0.3 deg).
- **GPS priors**, one per submap: the true position plus a Gauss-Markov error (1 m, 30 s), with
  a 0.1 rad compass heading, at the front-end's information.
- **robot-side loop closures**: a robot's own matcher (robot policy) joins its new submap to an
  earlier overlapping one; stood in for here by at most ``robot_matches`` constraints per new
  submap to the nearest earlier submaps (any robot, not its odometry neighbours) within
  ``match_radius_m``, at the true relative pose plus noise (3 cm, 0.3 deg). The GCS's own
  matcher runs for real in the bench, on everything else.

Open-submap revisions and robot poses are not recorded (the GCS's back-end does not build on
them). Every item is encoded by the runtime's own codec (``agent.runtime.codec``) into the
envelope the robot would have stored (unsigned: the bench's GCS runs insecure).
"""

from __future__ import annotations

import hashlib
import json
import struct
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol.submap import FREE, OCCUPIED, UNKNOWN, Submap, SubmapId

RES = 0.1
RECORD_HEADER = struct.Struct("<dHI")  # stamp, key length, payload length


@dataclass(frozen=True)
class FleetOptions:
    robots: int = 20
    minutes: float = 60.0
    seed: int = 0
    speed_mps: float = 0.25
    submap_m: float = 4.0
    max_submap_s: float = 60.0
    robot_matches: int = 1
    match_radius_m: float = 4.0
    gps_sigma_m: float = 1.0
    gps_tau_s: float = 30.0


def _hash(opts: FleetOptions) -> str:
    h = hashlib.blake2b(digest_size=8)
    h.update(json.dumps(asdict(opts), sort_keys=True).encode())
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()


def _tour(roadmap, rng: np.random.Generator, length_m: float) -> list[str]:
    """Road-map nodes of a random walk over at least ``length_m`` that never turns back."""
    names = list(roadmap.nodes)
    nbrs: dict[str, list[str]] = {n: [] for n in names}
    for a, b in roadmap.edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    visits = [names[int(rng.integers(len(names)))]]
    prev, dist = None, 0.0
    while dist < length_m:
        here = visits[-1]
        options = [n for n in nbrs[here] if n != prev] or nbrs[here]
        nxt = options[int(rng.integers(len(options)))]
        dist += float(np.hypot(*np.subtract(roadmap.nodes[nxt], roadmap.nodes[here])))
        prev = here
        visits.append(nxt)
    return visits


def ray_submap(occupied: NDArray[np.bool_], stops: NDArray[np.float64], sid: SubmapId,
               stamp: float, beams: int = 271, max_range: float = 20.0,
               fov: float = 1.5 * np.pi) -> Submap:
    """A submap opened at ``stops[0]`` (world poses ``(K, 3)``) of the scans taken at every stop,
    in the frame of the first, cropped to the cells seen (vectorised over stops, beams, samples).
    """
    x0, y0, th0 = stops[0]
    ang = np.linspace(-fov / 2, fov / 2, beams)
    t = np.arange(0.0, max_range, RES * 0.7)
    a = stops[:, 2, None] + ang[None, :]  # (K, B) world beam angles
    wx = stops[:, 0, None, None] + np.cos(a)[..., None] * t
    wy = stops[:, 1, None, None] + np.sin(a)[..., None] * t
    col = np.floor(wx / RES).astype(np.int64)
    row = np.floor(wy / RES).astype(np.int64)
    h, w = occupied.shape
    valid = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    hit = ~valid
    hit[valid] = occupied[row[valid], col[valid]]
    any_hit = hit.any(axis=-1)
    first = np.where(any_hit, hit.argmax(axis=-1), t.size)
    seen = np.arange(t.size) < first[..., None]
    c, s = np.cos(th0), np.sin(th0)  # world -> the submap's frame

    def local(px, py):
        dx, dy = px - x0, py - y0
        return c * dx + s * dy, -s * dx + c * dy

    fx, fy = local(wx[seen], wy[seen])
    k = np.minimum(first, t.size - 1)
    real = any_hit & np.take_along_axis(valid, k[..., None], axis=-1)[..., 0]
    hx, hy = local(np.take_along_axis(wx, k[..., None], axis=-1)[..., 0][real],
                   np.take_along_axis(wy, k[..., None], axis=-1)[..., 0][real])
    allx, ally = np.concatenate([fx, hx, [0.0]]), np.concatenate([fy, hy, [0.0]])
    ox = float(np.floor(allx.min() / RES) * RES - RES)
    oy = float(np.floor(ally.min() / RES) * RES - RES)
    gw = int(np.ceil((allx.max() - ox) / RES)) + 2
    gh = int(np.ceil((ally.max() - oy) / RES)) + 2
    occ = np.full((gh, gw), UNKNOWN, dtype=np.uint8)
    occ[np.floor((fy - oy) / RES).astype(np.int64), np.floor((fx - ox) / RES).astype(np.int64)] \
        = FREE
    occ[np.floor((hy - oy) / RES).astype(np.int64), np.floor((hx - ox) / RES).astype(np.int64)] \
        = OCCUPIED
    return Submap(id=sid, resolution=RES, origin=(ox, oy), occupancy=occ,
                  vertical=np.zeros_like(occ), stamp=stamp, closed=True)


def _gauss_markov(rng: np.random.Generator, stamps: NDArray, sigma: float, tau: float
                  ) -> NDArray[np.float64]:
    out = np.zeros((len(stamps), 2))
    e = rng.normal(0.0, sigma, 2)
    for k in range(len(stamps)):  # one step per submap (hundreds), not per reading
        if k:
            a = np.exp(-(stamps[k] - stamps[k - 1]) / tau)
            e = a * e + np.sqrt(1 - a * a) * rng.normal(0.0, sigma, 2)
        out[k] = e
    return out


def _robot_submaps(traj, opts: FleetOptions, end_s: float
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Open stamps of one robot's submaps (4 m of travel or ``max_submap_s``) and the close of
    the last."""
    ts = np.arange(traj.stamps[0], min(traj.end_time, end_s), 0.1)
    p = traj.pose_at(ts)
    travel = np.r_[0.0, np.cumsum(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1])))]
    opens = [0]
    for k in range(1, len(ts)):
        if (travel[k] - travel[opens[-1]] >= opts.submap_m
                or ts[k] - ts[opens[-1]] >= opts.max_submap_s):
            opens.append(k)
    return ts[opens], p[opens]


def record(opts: FleetOptions, path: Path, progress=None) -> dict:
    """Record the fleet into ``path`` (records in stamp order); returns its facts."""
    from agent.geometry import relative
    from agent.runtime.codec import event_messages, match_message
    from agent.sim.routes import DriveOptions, Trajectory
    from agent.sim.scenarios import urban500
    from agent.slam.events import GpsPrior, OdometryConstraint, SubmapClosed
    from protocol import envelope

    say = progress or (lambda s: None)
    scen = urban500.build(opts.seed)
    occupied = scen.world.occupancy > 0
    end_s = 60.0 * opts.minutes
    rng = np.random.default_rng([opts.seed, 19])
    drive = DriveOptions(speed=opts.speed_mps, pause=1.0)
    fleet = "scale"
    odo_info = np.diag([1 / 0.02**2, 1 / 0.02**2, 1 / np.deg2rad(0.3)**2])
    gps_info = np.diag([1 / opts.gps_sigma_m**2] * 2 + [1 / 0.1**2])
    match_info = np.diag([1 / 0.03**2, 1 / 0.03**2, 1 / np.deg2rad(0.3)**2])
    # (stamp, robot, order, outgoing): grids encoded at once (compressed), so a recording of
    # thousands of submaps never holds their cells
    items: list[tuple[float, str, str, object]] = []
    centres: list[tuple[float, SubmapId, NDArray]] = []  # close stamp, id, true pose
    for r in range(opts.robots):
        name = f"r{r + 1:02d}"
        visits = _tour(scen.roadmap, rng, opts.speed_mps * end_s * 1.2 + 100.0)
        wp = scen.roadmap.path(visits)
        d = wp[1] - wp[0]
        traj = Trajectory.drive(wp, float(np.arctan2(d[1], d[0])), drive,
                                start_time=float(rng.uniform(0.0, 60.0)))
        opens, poses = _robot_submaps(traj, opts, end_s)
        gps = _gauss_markov(rng, opens, opts.gps_sigma_m, opts.gps_tau_s)
        for k in range(len(opens) - 1):
            sid, nxt = SubmapId(name, k), SubmapId(name, k + 1)
            t_open, t_close = float(opens[k]), float(opens[k + 1])
            opened = {sid: t_open}
            stops = traj.pose_at(np.array([t_open, 0.5 * (t_open + t_close), t_close]))
            z_gps = np.r_[poses[k, :2] + gps[k], poses[k, 2] + rng.normal(0, 0.1)]
            for out in event_messages(fleet, name, GpsPrior(sid, z_gps, gps_info, t_open),
                                      t_open, opened):
                items.append((t_open, name, "0", out))
            sm = ray_submap(occupied, stops, sid, t_close)
            sm.revision = 2
            for out in event_messages(fleet, name, SubmapClosed(sm), t_close, opened):
                items.append((t_close, name, "1" + out.key[-4:], out))
            z = relative(poses[k], poses[k + 1]) + np.r_[rng.normal(0, 0.02, 2),
                                                         rng.normal(0, np.deg2rad(0.3))]
            for out in event_messages(fleet, name, OdometryConstraint(sid, nxt, z, odo_info,
                                                                      t_close),
                                      t_close, opened):
                items.append((t_close, name, "2", out))
            centres.append((t_close, sid, poses[k]))
        say(f"recorded robot {name}: {len(opens) - 1} submaps")
    # robot-side loop closures: each new submap to its nearest earlier ones (truth + noise)
    centres.sort(key=lambda c: c[0])
    xy = np.array([c[2][:2] for c in centres]).reshape(-1, 2)
    n_matches = 0
    for i, (stamp, sid, pose) in enumerate(centres):
        if opts.robot_matches <= 0 or i == 0:
            continue
        d = np.hypot(*(xy[:i] - xy[i]).T)
        taken = 0
        for j in np.argsort(d)[: 8 * opts.robot_matches]:
            other = centres[j][1]
            if d[j] > opts.match_radius_m or taken >= opts.robot_matches:
                break
            if other.robot == sid.robot and abs(other.seq - sid.seq) <= 2:
                continue
            z = relative(centres[j][2], pose) + np.r_[rng.normal(0, 0.03, 2),
                                                      rng.normal(0, np.deg2rad(0.3))]
            items.append((stamp + 0.5, sid.robot, "3",
                          match_message(fleet, sid.robot, other, sid, z, match_info, 0.9,
                                        stamp + 0.5)))
            taken += 1
            n_matches += 1
    items.sort(key=lambda it: (it[0], it[1], it[2]))
    seqs: dict[str, int] = {}
    n = counts_bytes = 0
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as f:
        for stamp, robot, _, out in items:
            seqs[robot] = seqs.get(robot, 0) + 1
            data = envelope.encode(out.body, sender=robot, seq=seqs[robot], stamp=stamp)
            key = out.key.encode()
            f.write(RECORD_HEADER.pack(stamp, len(key), len(data)) + key + data)
            n += 1
            counts_bytes += len(data)
    tmp.replace(path)
    submaps = len(centres)
    return {"records": n, "bytes": counts_bytes, "submaps": submaps,
            "constraints": 2 * submaps + n_matches, "robot_matches": n_matches,
            "robots": opts.robots, "robot_s": end_s, "fleet": fleet}


def recorded(opts: FleetOptions, root: Path, progress=None) -> tuple[Path, dict]:
    """The cached recording for ``opts`` under ``root`` (recorded first if missing)."""
    d = root / f"fleet-{_hash(opts)}"
    path, meta_path = d / "fleet.bin", d / "fleet.json"
    if path.is_file() and meta_path.is_file():
        return path, {**json.loads(meta_path.read_text()), "cached": True}
    d.mkdir(parents=True, exist_ok=True)
    import time

    t0 = time.perf_counter()
    meta = record(opts, path, progress)
    meta["record_s"] = time.perf_counter() - t0
    meta["options"] = asdict(opts)
    meta_path.write_text(json.dumps(meta, indent=1))
    return path, {**meta, "cached": False}


def read(path: Path) -> Iterator[tuple[float, str, bytes]]:
    """``(stamp, key, envelope)`` records of a recording, streamed in stamp order."""
    with path.open("rb") as f:
        while True:
            head = f.read(RECORD_HEADER.size)
            if len(head) < RECORD_HEADER.size:
                return
            stamp, nk, nd = RECORD_HEADER.unpack(head)
            key = f.read(nk).decode()
            yield stamp, key, f.read(nd)
