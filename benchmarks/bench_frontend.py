"""``magicmap bench frontend``: accuracy, speed and bandwidth of the local SLAM front-end.

Each selected robot of a simulator scenario (default ``phase2``) is simulated alone (its own
sensors; the other robots and the moving objects still appear in its scans) and fed to a
``LocalSlam``. Simulation time is not counted in the front-end's speed.

Figures, each beside its baseline from the same run:
- ``submap_err_cm_p50/p95``, ``submap_err_deg_p50/p95``: at every submap close (the 4 m mark),
  the pose relative to the submap origin (the odometry constraint ``z``) against ground truth
  ``relative(x_true(open), x_true(close))``; ``odometry_err_*``: the same for raw wheel
  odometry between the same two stamps (the baseline).
- ``scans_per_s``: scans registered and integrated per CPU second of this process (one core;
  ``time.process_time``, so other users of a shared machine do not count), beside the wall
  clock rate and the 10 Hz a robot needs.
- ``kbit_per_s``: bits on the wire per robot per second of robot time, encoded with the
  project's protocol envelopes (msgpack + zstd channels) by class: ``submap_grid`` (one per
  grid revision; SubmapClosed carries the same revision as the last SubmapUpdated, so it is not
  sent twice), ``submap_meta``, ``constraint`` (odometry and GPS), ``robot_pose`` (at
  ``--pose-rate`` Hz). Baselines: the paper's 10 kbit/s and the grids' raw (uncompressed) size.
- ``map_precision``/``map_recall``: each robot's closed submaps overlaid at their true origins
  against the ground-truth raster (``agent.eval.map_quality``, 0.1 m tolerance, recall over the
  wall cells that robot's laser hit within the grid's 15 m range of its path); baseline: the
  same submaps at the poses raw odometry gives.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from agent.eval.map_quality import map_quality
from agent.geometry import compose, relative, wrap_angle
from agent.sensors import LaserScan, Odometry
from agent.sim import FleetSimulator, load_scenario
from agent.slam import (
    GpsPrior,
    LocalSlam,
    LocalSlamOptions,
    OdometryConstraint,
    SubmapClosed,
    SubmapUpdated,
)
from agent.slam.overlay import overlay_occupied
from benchmarks.common import machine
from protocol import envelope, messages

PAPER_KBIT_S = 10.0


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="magicmap bench frontend")
    p.add_argument("--scenario", default="phase2")
    p.add_argument("--robots", default="all",
                   help="comma-separated robot names, or all (every robot of the scenario)")
    p.add_argument("--duration", type=float, default=100.0, help="seconds of robot time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pose-rate", type=float, default=1.0,
                   help="RobotPose messages per second counted in the bandwidth")
    return p.parse_args(argv)


class _Wire:
    """Encodes what the runtime would publish and counts bytes per class."""

    def __init__(self, robot: str) -> None:
        self.robot = robot
        self.seq = 0
        self.bytes: dict[str, int] = {"submap_grid": 0, "submap_meta": 0, "constraint": 0,
                                      "robot_pose": 0}
        self.raw_grid_bytes = 0
        self.opened: dict[int, float] = {}

    def send(self, cls: str, msg: messages.Message, stamp: float) -> None:
        self.seq += 1
        self.bytes[cls] += len(envelope.encode(msg, self.robot, self.seq, stamp))

    def event(self, ev: Any, stamp: float) -> None:
        if isinstance(ev, SubmapUpdated):
            sm = ev.submap
            opened = self.opened.setdefault(sm.id.seq, stamp)
            self.send("submap_meta", messages.SubmapMeta.from_submap(sm, opened), stamp)
            self.send("submap_grid", messages.SubmapGrid.from_submap(sm), stamp)
            self.raw_grid_bytes += 2 * sm.occupancy.size
        elif isinstance(ev, OdometryConstraint):
            self.opened.setdefault(ev.to.seq, stamp)
            self.send("constraint", _constraint("odometry", ev.frm, ev.to, ev.z, ev.information,
                                                stamp, self.robot), stamp)
        elif isinstance(ev, GpsPrior):
            self.send("constraint", _constraint("gps", ev.submap, None, ev.z, ev.information,
                                                stamp, self.robot), stamp)

    def pose(self, seq: int, pose: np.ndarray, stamp: float) -> None:
        msg = messages.RobotPose(robot=self.robot, submap_seq=seq,
                                 pose=tuple(float(v) for v in pose), stamp=stamp)
        self.send("robot_pose", msg, stamp)


def _constraint(kind, frm, to, z, info, stamp, robot) -> messages.Constraint:
    return messages.Constraint(
        id=messages.constraint_id(kind, frm, to), kind=kind, frm=frm, to=to,
        z=tuple(float(v) for v in z), information=tuple(tuple(float(v) for v in row)
                                                         for row in info),
        stamp=stamp, origin=robot)


def _run_robot(sim: FleetSimulator, robot: str, args: argparse.Namespace,
               datum: tuple[float, float]) -> dict[str, Any]:
    gt = sim.ground_truth
    if gt.seen is not None:
        gt.seen[:] = False
    readings = list(sim.readings(robot, args.duration))
    seen = gt.seen.copy() if gt.seen is not None else np.ones(gt.occupancy.shape, dtype=bool)
    slam = LocalSlam(robot, LocalSlamOptions(), datum=datum)
    wire = _Wire(robot)
    odo = None
    open_stamp = open_odo = None
    errs, odo_errs, gps_errs = [], [], []
    closed, origins_true, origins_odo = [], {}, {}
    next_pose = 0.0
    cpu = 0.0
    wall0 = time.perf_counter()
    for rd in readings:
        if isinstance(rd, Odometry):
            odo = np.asarray(rd.pose, dtype=np.float64)
        c0 = time.process_time()
        events = slam.add(rd)
        cpu += time.process_time() - c0
        if isinstance(rd, LaserScan) and open_stamp is None:
            open_stamp, open_odo = rd.stamp, odo
            origins_true[0] = gt.pose(robot, rd.stamp)
            origins_odo[0] = np.zeros(3)
        for ev in events:
            wire.event(ev, rd.stamp)
            if isinstance(ev, OdometryConstraint):
                truth = relative(gt.pose(robot, open_stamp), gt.pose(robot, rd.stamp))
                e = relative(truth, ev.z)
                errs.append((np.hypot(e[0], e[1]), abs(float(wrap_angle(e[2])))))
                if open_odo is not None and odo is not None:
                    d = relative(open_odo, odo)
                    eo = relative(truth, d)
                    odo_errs.append((np.hypot(eo[0], eo[1]), abs(float(wrap_angle(eo[2])))))
                    origins_odo[ev.to.seq] = compose(origins_odo[ev.frm.seq], d)
                origins_true[ev.to.seq] = gt.pose(robot, rd.stamp)
                open_stamp, open_odo = rd.stamp, odo
            elif isinstance(ev, SubmapClosed):
                closed.append(ev.submap)
            elif isinstance(ev, GpsPrior):
                # the prior is on the current submap's origin
                gps_errs.append(float(np.hypot(*(ev.z[:2] - origins_true[ev.submap.seq][:2]))))
        if rd.stamp >= next_pose:
            sid, pose = slam.current_pose()
            wire.pose(sid.seq, pose, rd.stamp)
            next_pose += 1.0 / args.pose_rate
    wall = time.perf_counter() - wall0
    for ev in slam.finish():
        wire.event(ev, readings[-1].stamp)
    duration = readings[-1].stamp - readings[0].stamp

    shape = gt.occupancy.shape
    res = gt.resolution

    def quality(origins):
        placed = [(sm, origins[sm.id.seq] if sm.id.seq in origins else None) for sm in closed]
        placed = [(sm, p) for sm, p in placed if p is not None]
        est = overlay_occupied(placed, shape, gt.origin, res)
        # odometry origins live in the robot's start frame: put them in the fleet frame
        return map_quality(est, gt.origin, res, gt.occupancy, res, gt.origin, tolerance=0.1,
                           truth_mask=seen)

    # recall over the wall cells this robot's laser hit within the grid's range of its path
    # (a submap integrates returns up to GridOptions.max_range; farther walls are not its job)
    stamps = np.array([rd.stamp for rd in readings if isinstance(rd, LaserScan)])
    path = gt.pose(robot, stamps)[:, :2]
    rows, cols = np.nonzero(seen)
    cells = np.stack([gt.origin[0] + (cols + 0.5) * res, gt.origin[1] + (rows + 0.5) * res], -1)
    near, _ = cKDTree(path).query(cells, distance_upper_bound=slam.options.grid.max_range)
    seen = np.zeros_like(seen)
    seen[rows[np.isfinite(near)], cols[np.isfinite(near)]] = True
    start = origins_true[0]
    q_true = quality(origins_true)
    q_odo = quality({k: compose(start, v) for k, v in origins_odo.items()})
    return {
        "robot": robot, "errs": errs, "odo_errs": odo_errs, "gps_errs": gps_errs,
        "scans": slam.stats.scans, "cpu": cpu, "wall": wall, "duration": duration,
        "bytes": wire.bytes, "raw_grid_bytes": wire.raw_grid_bytes,
        "stats": slam.stats, "gps": slam.gps.counters if slam.gps else None,
        "q_true": q_true, "q_odo": q_odo, "submaps": len(closed),
    }


def run(argv: list[str]) -> dict[str, Any]:
    args = _parse(argv)
    sc = load_scenario(args.scenario, seed=args.seed)
    sim = FleetSimulator(sc, seed=args.seed)
    robots = (sc.robot_names if args.robots == "all" else
              [r.strip() for r in args.robots.split(",") if r.strip()])
    runs = [_run_robot(sim, r, args, sc.datum) for r in robots]

    e = np.array([x for r in runs for x in r["errs"]])
    o = np.array([x for r in runs for x in r["odo_errs"]])
    scans = sum(r["scans"] for r in runs)
    cpu = sum(r["cpu"] for r in runs)
    wall = sum(r["wall"] for r in runs)
    robot_seconds = sum(r["duration"] for r in runs)
    by_class = {k: sum(r["bytes"][k] for r in runs) * 8 / 1000 / robot_seconds
                for k in runs[0]["bytes"]}
    raw = sum(r["raw_grid_bytes"] for r in runs) * 8 / 1000 / robot_seconds
    gps = [x for r in runs for x in r["gps_errs"]]
    return {
        "scenario": args.scenario, "robots": robots, "duration_s": args.duration,
        "machine": machine(),
        "submaps": int(len(e)),
        "submap_err_cm_p50": float(np.median(e[:, 0]) * 100),
        "submap_err_cm_p95": float(np.percentile(e[:, 0], 95) * 100),
        "submap_err_deg_p50": float(np.degrees(np.median(e[:, 1]))),
        "submap_err_deg_p95": float(np.degrees(np.percentile(e[:, 1], 95))),
        "odometry_err_cm_p50": float(np.median(o[:, 0]) * 100),
        "odometry_err_cm_p95": float(np.percentile(o[:, 0], 95) * 100),
        "odometry_err_deg_p50": float(np.degrees(np.median(o[:, 1]))),
        "scans": int(scans),
        "scans_per_s": scans / cpu,
        "scans_per_s_wall": scans / wall,
        "kbit_per_s": float(sum(by_class.values())),
        "kbit_per_s_by_class": by_class,
        "kbit_per_s_raw_grids": raw,
        "paper_kbit_per_s": PAPER_KBIT_S,
        "map_precision": float(np.mean([r["q_true"].precision for r in runs])),
        "map_recall": float(np.mean([r["q_true"].recall for r in runs])),
        "map_precision_odometry": float(np.mean([r["q_odo"].precision for r in runs])),
        "map_recall_odometry": float(np.mean([r["q_odo"].recall for r in runs])),
        "gps_priors": len(gps),
        "gps_prior_err_m_p50": float(np.median(gps)) if gps else float("nan"),
        "per_robot": {
            r["robot"]: {
                "submaps": len(r["errs"]),
                "err_cm_p50": float(np.median([x[0] for x in r["errs"]]) * 100),
                "err_cm_p95": float(np.percentile([x[0] for x in r["errs"]], 95) * 100),
                "odometry_err_cm_p50": float(np.median([x[0] for x in r["odo_errs"]]) * 100),
                "scans_per_s": r["scans"] / r["cpu"],
                "registration_failed": r["stats"].registration_failed,
                "registration_rejected": r["stats"].registration_rejected,
                "slip_scans": r["stats"].slip_scans,
            } for r in runs if r["errs"]
        },
        "registration_failed": int(sum(r["stats"].registration_failed for r in runs)),
        "registration_rejected": int(sum(r["stats"].registration_rejected for r in runs)),
    }


def markdown(r: dict[str, Any]) -> str:
    c = r["kbit_per_s_by_class"]
    per = "".join(
        f"| {name} | {v['submaps']} | {v['err_cm_p50']:.2f} | {v['err_cm_p95']:.2f} | "
        f"{v['odometry_err_cm_p50']:.2f} | {v['scans_per_s']:.0f} | "
        f"{v['registration_failed']} / {v['registration_rejected']} |\n"
        for name, v in r.get("per_robot", {}).items())
    lines = [
        f"Scenario `{r['scenario']}`, robots {', '.join(r['robots'])}, {r['duration_s']:g} s "
        f"each; {r['submaps']} submap closes, {r['scans']} scans.",
        "",
        "| figure | front-end | baseline |",
        "|---|---|---|",
        f"| pose error at the 4 m mark, median (cm) | {r['submap_err_cm_p50']:.2f} | "
        f"{r['odometry_err_cm_p50']:.2f} (raw odometry) |",
        f"| pose error at the 4 m mark, p95 (cm) | {r['submap_err_cm_p95']:.2f} | "
        f"{r['odometry_err_cm_p95']:.2f} (raw odometry) |",
        f"| heading error at the 4 m mark, median (deg) | {r['submap_err_deg_p50']:.3f} | "
        f"{r['odometry_err_deg_p50']:.3f} (raw odometry) |",
        f"| heading error at the 4 m mark, p95 (deg) | {r['submap_err_deg_p95']:.3f} | goal 0.2 |",
        f"| scans per CPU second (one core) | {r['scans_per_s']:.0f} | 10 (one robot's laser); "
        f"goal 100 |",
        f"| scans per wall second (shared machine) | {r['scans_per_s_wall']:.0f} | |",
        f"| wire kbit/s per robot | {r['kbit_per_s']:.2f} | {r['paper_kbit_per_s']:.0f} (paper); "
        f"{r['kbit_per_s_raw_grids']:.1f} (grids uncompressed) |",
        f"| - submap grids | {c['submap_grid']:.2f} | |",
        f"| - submap meta | {c['submap_meta']:.2f} | |",
        f"| - constraints (odometry + GPS) | {c['constraint']:.2f} | |",
        f"| - robot poses | {c['robot_pose']:.2f} | |",
        f"| occupied-cell precision, submaps at true origins (0.1 m) | {r['map_precision']:.3f} "
        f"| {r['map_precision_odometry']:.3f} (at raw-odometry origins) |",
        f"| occupied-cell recall, submaps at true origins (0.1 m) | {r['map_recall']:.3f} | "
        f"{r['map_recall_odometry']:.3f} (at raw-odometry origins) |",
        f"| GPS priors emitted / median error (m) | {r['gps_priors']} / "
        f"{r['gps_prior_err_m_p50']:.2f} | |",
        "",
        f"Registrations failed {r['registration_failed']}, rejected by the EKF gate "
        f"{r['registration_rejected']} (a robot's view blocked by another robot close ahead, "
        "open yards with few returns).",
        "",
        "| robot | submaps | err p50 (cm) | err p95 (cm) | odometry p50 (cm) | scans/CPU s | "
        "failed / rejected |",
        "|---|---|---|---|---|---|---|",
        per,
    ]
    return "\n".join(lines)
