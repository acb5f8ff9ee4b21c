"""The demo report: what a run achieved against ground truth, and what it cost.

Inputs are what a user of the fleet can see: every agent's end state read over Zenoh (graph and
digest queryables), the GCS's global map (map queryable), and the summary each agent writes when
it stops (traffic by class, cycle timings, the robot's own trajectory as ``(stamp, submap,
pose in submap)``). Ground truth comes from the simulator's scenario (its trajectories and world
raster), never from the agents.

Figures (``report.json`` keys; ``report.md`` shows the same):

- ``ate_m``: RMS position error of every robot's trajectory, each sample placed with the
  master's final pose of its submap, against the true pose at that stamp (no alignment: GPS
  ties the fleet frame to the world). ``ate_per_robot_m`` splits it. ``ate_targets``: issue
  19's targets and whether they were met (:func:`ate_targets`).
- ``max_pose_disagreement_m`` / ``_deg``: the largest difference between any agent's pose of a
  submap and the master's at the stop, which the demo's stopping rule holds under the lockdown
  threshold; ``disagreement_after_robots``: the same measured at a fixed time (``after_robots_s``,
  30 s of robot time) after the last robot finished; ``converged_after_robots_s``: how long
  after that the stopping rule was met.
- ``kbit_per_s_per_robot``: the largest robot's sent kbit (puts, query replies to fleet
  members and its own queries, all classes, from time 0 until it stopped) per robot second
  mapped (the run's ``robot_seconds``); ``traffic`` splits by class and by key kind
  (``by_kind``), says what was produced (``emitted``), and counts the answers to the demo's
  own polls apart.
- ``all_agents_complete``: every agent holds exactly the same items (submap metas and grids at
  the same revision, constraints, lockdowns) as every other: their full digests at the moment
  the end state was seen, or (when it never was) their stores after the stop.
- ``map_quality``: occupied-cell precision / recall against the world raster.
- ``timings_ms``: optimiser, matcher and builder time per cycle (median, 95th pct, max).
- ``wall_s``, ``realtime_factor``: wall time of the whole run and robot seconds per wall second.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zstandard

from agent.eval.fleet import (
    ate,
    ate_split,
    estimated_trajectories,
    gps_average_baseline,
    max_disagreement,
)

#: most bytes a raw map reply may decompress to (8192 x 8192 cells x 3 channels)
MAX_RAW_MAP_BYTES = 8192 * 8192 * 3


def decode_raw_map(raw: bytes | None):
    """The GlobalMap of a ``format=raw`` map reply (see ``agent.runtime.queries``).

    The reply comes from another host, so it is bounded: its shape must be 2 or 3 positive
    sides of at most :data:`MAX_RAW_MAP_BYTES` cells, and its zstd frame must declare exactly
    that many bytes before anything is decompressed (a bomb is refused, not inflated). Raises
    ``ValueError`` saying why."""
    if raw is None:
        return None
    from agent.mapbuilder.builder import GlobalMap

    try:
        d = msgpack.unpackb(raw, raw=False, max_bin_len=MAX_RAW_MAP_BYTES,
                            max_array_len=16, max_map_len=16)
        shape = tuple(int(v) for v in d["shape"])
        blob = d["data"]
    except Exception as err:  # noqa: BLE001 - any malformed reply is one kind of error
        raise ValueError(f"raw map reply is malformed: {type(err).__name__}: {err}"[:300]
                         ) from None
    n = int(np.prod(shape)) if shape else 0
    if not (len(shape) in (2, 3) and min(shape) > 0 and n <= MAX_RAW_MAP_BYTES
            and (len(shape) == 2 or shape[2] == 3) and isinstance(blob, bytes)):
        raise ValueError(f"raw map reply: shape {shape[:4]} is not a map of at most "
                         f"{MAX_RAW_MAP_BYTES} cells")
    try:
        declared = zstandard.frame_content_size(blob)
        if declared != n:
            raise ValueError(f"raw map reply: frame declares {declared} bytes, shape needs {n}")
        cells = zstandard.ZstdDecompressor(max_window_size=1 << 23).decompress(
            blob, max_output_size=n)
    except zstandard.ZstdError as err:
        raise ValueError(f"raw map reply: corrupt zstd frame ({err})") from None
    if len(cells) != n:
        raise ValueError(f"raw map reply: {len(cells)} bytes for a shape of {n}")
    data = np.frombuffer(cells, dtype=np.uint8).reshape(shape)
    if data.ndim == 3:
        r, g, b = data[..., 0], data[..., 1], data[..., 2]
    else:
        r = data
        g = b = np.zeros_like(data)
    return GlobalMap(r=np.ascontiguousarray(r), g=np.ascontiguousarray(g),
                     b=np.ascontiguousarray(b), origin=tuple(d["origin"]),
                     resolution=float(d["resolution"]))


def _map_or_none(raw: bytes | None):
    try:
        return decode_raw_map(raw)
    except ValueError as err:  # a hostile or broken reply: the report goes on without a map
        import logging

        logging.getLogger(__name__).warning("map reply refused: %s", err)
        return None


def baseline_without_loop_closures(store_path: Path, summaries: dict, ground_truth
                                   ) -> float | None:
    """ATE (m) had the fleet used odometry and GPS only: the master's stored constraints minus
    every loop closure, optimised from scratch with the same optimiser (measured in the same
    run, so the loop closures' contribution is visible beside ``ate_m``)."""
    from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions
    from agent.runtime.codec import apply
    from agent.runtime.fleet_graph import FleetGraph
    from agent.store import Store
    from protocol import envelope
    from protocol.messages import Constraint

    if not Path(store_path).exists():
        return None
    g = FleetGraph(honour_lockdowns=False)
    with Store(store_path) as st:
        for item in st.items():
            if "/constraints/" not in item.key:
                continue
            body = envelope.decode(item.payload, key_expr=item.key).body
            if isinstance(body, Constraint) and body.kind != "match":
                apply(g, body)
    if len(g.graph) == 0:
        return None
    SpaOptimizer(SpaOptions()).optimize(g.graph)
    nodes = [{"robot": k.robot, "seq": int(k.seq), "pose": [float(v) for v in p]}
             for k, p in g.poses().items()]
    est = estimated_trajectories(summaries, {"nodes": nodes})
    return ate(est, ground_truth)[0] if est else None


def map_quality(gmap, ground_truth, tolerance_m: float = 0.2) -> dict[str, float] | None:
    """Occupied-cell precision and recall within ``tolerance_m`` (``agent.eval.map_quality``);
    recall counts only true cells some simulated beam hit (what any map could contain)."""
    if gmap is None:
        return None
    from agent.eval.map_quality import map_quality as quality

    seen = ground_truth.seen if ground_truth.seen is not None and ground_truth.seen.any() \
        else None
    q = quality(gmap.r, gmap.origin, float(gmap.resolution), ground_truth.occupancy,
                truth_resolution=float(ground_truth.resolution),
                truth_origin=ground_truth.origin, tolerance=tolerance_m, truth_mask=seen)
    return {"precision": q.precision, "recall": q.recall, "f1": q.f1,
            "estimated_cells": q.estimated_cells, "truth_cells": q.truth_cells,
            "tolerance_m": tolerance_m}


def simulated_truth(scenario, seed: int, duration: float, fixes: dict | None = None):
    """Ground truth with the ``seen`` raster filled: the simulator replayed (without the
    agents; it runs far faster than real time) so recall is judged on what was observable.
    ``fixes``, when given, collects every robot's GPS fixes of the same replay."""
    from agent.sensors import GpsFix
    from agent.sim import FleetSimulator

    sim = FleetSimulator(scenario, seed=seed)
    for robot, reading in sim.run(duration):
        if fixes is not None and isinstance(reading, GpsFix):
            fixes.setdefault(robot, []).append(reading)
    return sim.ground_truth


def _timing(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": 0.0, "p95": 0.0, "max": 0.0, "cycles": 0}
    a = np.asarray(values) * 1000.0
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "cycles": len(values)}


def completeness(held: dict[str, dict[str, int] | None]
                 ) -> tuple[dict[str, int], dict[str, list[str]]]:
    """Every item any agent holds (key -> highest revision) and, per agent, what it lacks of
    them (``held``: agent -> key -> revision at the end state, or from the stores)."""
    union: dict[str, int] = {}
    for e in held.values():
        for k, v in (e or {}).items():
            union[k] = max(v, union.get(k, -1))
    missing = {a: (sorted(k for k, v in union.items() if (e or {}).get(k, -1) < v)
                   if e is not None else ["(no digest)"]) for a, e in held.items()}
    return union, missing


def traffic_per_agent(summaries: dict, duration: float) -> dict[str, dict[str, Any]]:
    """Each agent's traffic per robot second mapped, by class, key kind and cause."""
    traffic = {}
    for aid, s in summaries.items():
        if not s:
            continue
        t = s["stats"]["transport"]
        # Everything sent from time 0 to the stop (the last grids and the catch-up go out
        # after the robots finish) over the robot seconds mapped: what mapping those seconds
        # cost. Dividing by the time until the stop instead would make the figure fall the
        # longer the demo waits for its end state.
        robot_s = max(float(duration), 1e-9)
        classes = {c: (v["sent_bytes"] + v["reply_bytes"]) * 8 / 1000.0 / robot_s
                   for c, v in t.get("classes", {}).items()}
        published = sum(v["sent_bytes"] for v in t.get("classes", {}).values())
        observer = t.get("observer_reply_bytes", 0) * 8 / 1000.0 / robot_s
        # the queries this agent sent (resync's digest and item requests) go over the same
        # radio: counted in the figure too, beside the classes
        queries = t.get("query_bytes", 0) * 8 / 1000.0 / robot_s
        traffic[aid] = {"kbit_per_s": sum(classes.values()) + queries,
                        "by_class_kbit_per_s": classes, "query_kbit_per_s": queries,
                        "published_kbit_per_s": published * 8 / 1000.0 / robot_s,
                        "answered_kbit_per_s": sum(classes.values())
                        - published * 8 / 1000.0 / robot_s,
                        "observer_kbit_per_s": observer,
                        "kbit_per_s_until_stop": (sum(classes.values()) + queries) * robot_s
                        / max(float(s.get("clock_end", 0.0)), 1e-9),
                        "sent_bytes": t.get("sent_bytes"),
                        "replaced": {c: v["replaced"] for c, v in t.get("classes", {}).items()},
                        # where the bytes went (what the keys name) and what was produced
                        "by_kind": t.get("by_kind", {}),
                        "emitted": s["stats"].get("emitted", {}),
                        "open_revisions": s["stats"].get("open_revisions", {}),
                        # grids sent as deltas, and poses a still robot did not send
                        "delta_grids": s["stats"].get("delta_grids", {}),
                        "poses_skipped": s["stats"].get("poses_skipped", 0),
                        # messages that shared a put under one signature (protocol.frames)
                        "frames": {"sent": t.get("frames_sent", 0),
                                   "messages": t.get("framed_messages", 0)}}
    return traffic


def cycle_timings(summaries: dict) -> dict[str, dict[str, Any]]:
    """Each agent's optimiser, matcher and builder time per cycle, and what its cycles did."""
    timings = {}
    for aid, s in summaries.items():
        if not s:
            continue
        cyc = s.get("cycles", [])
        timings[aid] = {
            "optimize": _timing([c["optimize_s"] for c in cyc if c["optimize_s"] > 0]),
            "match": _timing([c["match_s"] for c in cyc if c["matches_tried"] > 0]),
            "build": _timing([c["build_s"] for c in cyc if c["build_s"] > 0]),
            "matches_tried": sum(c["matches_tried"] for c in cyc),
            "matches_accepted": sum(c["matches"] for c in cyc),
            "lockdowns_sent": sum(c["lockdowns"] for c in cyc),
        }
    return timings


#: issue 19's ATE targets for the demo (the paper's 0.57 m vs imagery is the long mission's):
#: GPS alone, the ATE within 10 % of what GPS allows (``gps_average_baseline``) and the map
#: consistent to 2 cm after one rigid fit; with surveyed start poses, 5 cm absolute
ATE_OVER_GPS_BOUND = 1.1
ATE_ALIGNED_MAX_M = 0.02
ATE_SURVEYED_MAX_M = 0.05


def ate_targets(ate_m: float | None, ate_aligned_m: float | None, gps_bound_m: float | None,
                surveyed_start: bool) -> dict[str, Any]:
    """The demo's ATE targets and whether the run met them (``None``: a figure is missing).
    ``ate_max_m`` is 1.1 x the GPS-average bound, or 0.05 m with a surveyed start;
    ``aligned_max_m`` is 0.02 m on the GPS-only demo (None with a surveyed start)."""
    def within(v: float | None, bound: float | None) -> bool | None:
        if v is None or bound is None or not np.isfinite(v):
            return None
        return bool(v <= bound)

    if surveyed_start:
        ate_max, aligned_max = ATE_SURVEYED_MAX_M, None
        rule = f"surveyed start: ATE <= {ATE_SURVEYED_MAX_M} m"
    else:
        ate_max = None if gps_bound_m is None else ATE_OVER_GPS_BOUND * gps_bound_m
        aligned_max = ATE_ALIGNED_MAX_M
        rule = (f"ATE <= {ATE_OVER_GPS_BOUND} x gps_average_baseline, aligned ATE <= "
                f"{ATE_ALIGNED_MAX_M} m")
    ate_ok = within(ate_m, ate_max)
    aligned_ok = within(ate_aligned_m, aligned_max) if aligned_max is not None else True
    met = None if ate_ok is None or aligned_ok is None else bool(ate_ok and aligned_ok)
    return {"rule": rule, "ate_max_m": ate_max, "aligned_max_m": aligned_max,
            "ate_ok": ate_ok, "aligned_ok": aligned_ok, "met": met}


def build_report(*, scenario, seed: int, robots: list[str], master: str, duration: float,
                 scale: float, wall_s: float, final, held: dict, summaries: dict,
                 raw_map: bytes | None, faults, exit_codes: dict,
                 converged_at: float | None, run_dir: Path,
                 recovery: list | None = None, surveyed_start: bool = False,
                 robots_done_at: float | None = None,
                 disagreement_after_robots: dict | None = None) -> dict[str, Any]:
    fixes: dict = {}
    gt = simulated_truth(scenario, seed, duration, fixes)
    graphs = final.graphs
    mg = graphs.get(master)
    dt, dr = max_disagreement(graphs, master)
    est = estimated_trajectories(summaries, mg)
    ate_all, ate_per = ate(est, gt)
    ate_aligned, _ = ate(est, gt, align=True)
    # share of each robot's trajectory the master could place (a robot with no GPS fix and no
    # loop closure to the rest stays unplaced, and its samples are not in the ATE)
    coverage = {a: (len(est[a]) / len(s["trajectory"]) if a in est and s["trajectory"] else 0.0)
                for a, s in summaries.items() if s and a in robots}
    master_store = Path(run_dir) / "store" / f"{master}.sqlite"
    ate_no_loops = baseline_without_loop_closures(master_store, summaries, gt)
    gmap = _map_or_none(raw_map)
    union, missing = completeness(held)
    complete = all(not m for m in missing.values())
    traffic = traffic_per_agent(summaries, duration)
    kbps = max((traffic[r]["kbit_per_s"] for r in robots if r in traffic), default=float("nan"))
    timings = cycle_timings(summaries)
    rejects = {a: s["stats"]["rejects"] for a, s in summaries.items() if s}
    # clock time at which each robot had processed its last reading: later than the run's
    # length means the machine could not keep up with the clock scale
    finished = {a: s.get("sensors_done_at") for a, s in summaries.items()
                if s and a in robots}
    # final grids each agent holds, placed in its graph or not
    held = {a: (g or {}).get("closed_submaps", 0) for a, g in graphs.items()}
    gps_bound = gps_average_baseline(fixes, gt, scenario.datum)
    return {
        "scenario": scenario.name, "seed": seed, "agents": [master, *robots],
        "robot_seconds": duration, "clock_scale": scale,
        "wall_s": wall_s, "realtime_factor": duration / wall_s if wall_s > 0 else None,
        "ate_m": ate_all, "ate_per_robot_m": ate_per, "ate_aligned_m": ate_aligned,
        "ate_without_loop_closures_m": ate_no_loops,
        "ate_split": ate_split(est, gt),
        "gps_average_baseline": gps_bound,
        "ate_targets": ate_targets(ate_all, ate_aligned, gps_bound.get("ate_m"),
                                   surveyed_start),
        "surveyed_start": surveyed_start,
        "trajectory_placed_fraction": coverage,
        "max_pose_disagreement_m": dt, "max_pose_disagreement_deg": float(np.rad2deg(dr)),
        "kbit_per_s_per_robot": kbps, "traffic": traffic,
        "all_agents_complete": complete, "missing_items": {a: m[:20] for a, m in missing.items()},
        "items": len(union),
        "submaps": (mg or {}).get("submaps", 0),
        "closed_submaps_held": held,
        "constraints": (mg or {}).get("constraints", 0),
        "constraint_kinds": (mg or {}).get("constraint_kinds", {}),
        "lockdowns": (mg or {}).get("lockdowns", 0),
        "map_quality": map_quality(gmap, gt),
        "map_quality_1m": map_quality(gmap, gt, tolerance_m=1.0),
        "map_size_m": (None if gmap is None else
                       [gmap.r.shape[1] * gmap.resolution, gmap.r.shape[0] * gmap.resolution]),
        "timings_ms": timings,
        "rejected_payloads": rejects,
        "faults": str(faults) if faults else None,
        "recovery": recovery or [],
        "converged_at_s": converged_at,
        "robots_done_at_s": robots_done_at,
        "converged_after_robots_s": (None if converged_at is None or robots_done_at is None
                                     else converged_at - robots_done_at),
        "disagreement_after_robots": disagreement_after_robots,
        "exit_codes": exit_codes,
        "sensors_finished_at_s": finished,
        "run_dir": str(run_dir),
    }


ROBOT_COLOURS = [(220, 40, 40), (40, 90, 230), (230, 140, 0), (150, 40, 200), (0, 160, 160),
                 (200, 0, 120), (120, 120, 0)]
TRUTH_COLOUR = (0, 170, 0)
ODOMETRY_COLOUR = (110, 150, 230)
MATCH_COLOUR = (255, 0, 255)


def draw_map(gmap, gt, summaries: dict, master_graph: dict | None) -> np.ndarray:
    """RGB picture: the master's map, true paths (green), estimated paths (one colour per
    robot), and the constraint graph (odometry light blue, loop closures magenta)."""
    from agent.mapbuilder.builder.outputs import draw_polylines, map_image

    img = np.repeat(map_image(gmap)[:, :, None], 3, axis=2)
    poses = {(n["robot"], n["seq"]): np.asarray(n["pose"]) for n in (master_graph or {})
             .get("nodes", [])}
    for kind, colour in (("odometry", ODOMETRY_COLOUR), ("match", MATCH_COLOUR),
                         ("operator", MATCH_COLOUR)):
        seg = [[poses[tuple(e["frm"])][:2], poses[tuple(e["to"])][:2]]
               for e in (master_graph or {}).get("edges", [])
               if e["kind"] == kind and tuple(e["frm"]) in poses and tuple(e["to"]) in poses]
        if seg:
            draw_polylines(img, gmap, np.array(seg), colour)
    est = estimated_trajectories(summaries, master_graph)
    for i, robot in enumerate(sorted(gt.trajectories)):
        tr = est.get(robot)
        if tr is None or len(tr) < 2:
            continue
        truth = gt.pose(robot, tr[:, 0])[:, :2]
        draw_polylines(img, gmap, np.stack([truth[:-1], truth[1:]], axis=1), TRUTH_COLOUR, 2)
        p = tr[:, 1:3]
        draw_polylines(img, gmap, np.stack([p[:-1], p[1:]], axis=1),
                       ROBOT_COLOURS[i % len(ROBOT_COLOURS)], 2)
    if poses:
        pts = np.array([p[:2] for p in poses.values()])
        tiny = np.stack([pts - 0.15, pts + 0.15], axis=1)
        draw_polylines(img, gmap, tiny, (0, 0, 0), 2)
    return img


def markdown(r: dict[str, Any]) -> str:
    def f(v: Any, nd: int = 3) -> str:
        return f"{v:.{nd}f}" if isinstance(v, float) else str(v)

    sp = r.get("ate_split") or {}
    gb = r.get("gps_average_baseline") or {}
    fx = r.get("disagreement_after_robots") or {}
    survey = (" Surveyed start: each robot's first submap fixed at its staging pose by an "
              "operator constraint (5 cm, 1 deg)." if r.get("surveyed_start") else "")
    tg = r.get("ate_targets") or {}
    if r.get("surveyed_start"):
        ate_target = f"<= {f(tg.get('ate_max_m'), 2)} m (surveyed start)"
    else:
        ate_target = (f"<= {f(tg.get('ate_max_m'), 2)} m = {ATE_OVER_GPS_BOUND} x what GPS "
                      "allows (below)")
    ate_target += f": {'met' if tg.get('ate_ok') else 'not met'}"
    aligned_target = ("" if tg.get("aligned_max_m") is None else
                      f"<= {f(tg['aligned_max_m'], 2)} m: "
                      f"{'met' if tg.get('aligned_ok') else 'not met'}")
    lines = [
        f"# magicmap demo: {r['scenario']} fleet ({len(r['agents'])} agents)", "",
        f"Run directory `{r['run_dir']}`; {f(r['robot_seconds'], 0)} s of robot time at a "
        f"{f(r['clock_scale'], 1)}x clock; faults: {r['faults'] or 'none'}.{survey}", "",
        "| figure | value | target |", "|---|---|---|",
        f"| wall time | {f(r['wall_s'], 1)} s | <= 180 s |",
        f"| real-time factor (robot s / wall s) | {f(r['realtime_factor'], 2)} | |",
        "| robots done with their readings at (clock s) | " + ", ".join(
            f"{k} {f(v, 0)}" for k, v in r.get("sensors_finished_at_s", {}).items())
        + f" | {f(r['robot_seconds'], 0)} = keeping up |",
        f"| ATE vs ground truth | {f(r['ate_m'])} m | {ate_target} |",
        f"| ATE after one rigid SE(2) alignment | {f(r['ate_aligned_m'])} m | "
        f"{aligned_target} |",
        f"| of the ATE: common offset / rotation / rest after the offset | "
        f"{f(sp.get('offset_m'))} m / {f(sp.get('rotation_deg'), 2)} deg / "
        f"{f(sp.get('after_offset_m'))} m | |",
        f"| baseline: perfect map placed by the mean of all usable GPS fixes (same data) | "
        f"{f(gb.get('ate_m'))} m | what GPS allows |",
        f"| baseline: ATE without loop closures (same run) | "
        f"{f(r['ate_without_loop_closures_m'])} m | |",
        f"| largest pose disagreement with master, at the stop (the stopping rule) | "
        f"{f(r['max_pose_disagreement_m'] * 100, 2)} cm / {f(r['max_pose_disagreement_deg'], 3)}"
        f" deg | <= 5 cm |",
        f"| the same, {f(fx.get('after_robots_s'), 0)} s after the robots finished | "
        f"{f(fx.get('max_m', float('nan')) * 100, 2)} cm | <= 5 cm |",
        f"| end state reached after the robots finished | "
        f"{f(r['converged_after_robots_s'], 0)} s of robot time | |",
        f"| traffic, largest robot (per robot second mapped) | "
        f"{f(r['kbit_per_s_per_robot'], 2)} kbit/s | <= 10 kbit/s (paper ~10) |",
        f"| every agent holds every item | {r['all_agents_complete']} ({r['items']} items) | "
        "True |",
        f"| submaps / constraints / lockdowns (master) | {r['submaps']} / {r['constraints']} / "
        f"{r['lockdowns']} | |",
    ]
    for mq in (r.get("map_quality"), r.get("map_quality_1m")):
        if mq:
            lines.append(f"| map: occupied precision / recall (+-{mq['tolerance_m']} m) | "
                         f"{f(mq['precision'])} / {f(mq['recall'])} | |")
    for rec in r.get("recovery", []):
        lines.append(f"| catch-up after link return at {f(rec['link_return_s'], 0)} s | "
                     f"{f(rec['recovered_after_s'], 1)} s of robot time "
                     f"({rec['submaps_to_catch_up']} submaps) | <= 10 s |")
    lines += ["", "## Traffic by class (kbit/s of robot time)", "",
              "| agent | CONTROL | POSE | GRID | queries sent | total | "
              "of it: published / query replies | besides: answers to the demo's observer |",
              "|---|---|---|---|---|---|---|---|"]
    for a, t in r["traffic"].items():
        c = t["by_class_kbit_per_s"]
        lines.append(f"| {a} | {f(c.get('CONTROL', 0.0), 2)} | {f(c.get('POSE', 0.0), 2)} | "
                     f"{f(c.get('GRID', 0.0), 2)} | {f(t.get('query_kbit_per_s', 0.0), 2)} | "
                     f"{f(t['kbit_per_s'], 2)} | "
                     f"{f(t['published_kbit_per_s'], 2)} / {f(t['answered_kbit_per_s'], 2)} | "
                     f"{f(t.get('observer_kbit_per_s', 0.0), 2)} |")
    lines += ["", "## Bytes sent by what the key names (messages / kB)", "",
              "| agent | kind | messages | kB |", "|---|---|---|---|"]
    for a, t in r["traffic"].items():
        for kind, v in t.get("by_kind", {}).items():
            lines.append(f"| {a} | {kind} | {v['messages']} | {f(v['bytes'] / 1000.0, 1)} |")
    lines += ["", "## Time per cycle (ms: median / 95th percentile / max)", "",
              "| agent | optimiser | matcher | builder | matches tried / accepted | "
              "lockdowns sent |", "|---|---|---|---|---|---|"]
    for a, t in r["timings_ms"].items():
        def m(d: dict) -> str:
            return f"{d['median']:.1f} / {d['p95']:.1f} / {d['max']:.1f} ({d['cycles']})"
        lines.append(f"| {a} | {m(t['optimize'])} | {m(t['match'])} | {m(t['build'])} | "
                     f"{t['matches_tried']} / {t['matches_accepted']} | {t['lockdowns_sent']} |")
    lines += ["", "ATE per robot (m): " + ", ".join(f"{k} {v:.3f}" for k, v in
                                                    r["ate_per_robot_m"].items()),
              "", "Share of each robot's trajectory in submaps the master placed: " + ", ".join(
                  f"{k} {v:.0%}" for k, v in r.get("trajectory_placed_fraction", {}).items()), ""]
    if not r["all_agents_complete"]:
        lines.append("Missing items: " + json.dumps(r["missing_items"]))
    lines += ["", "`map.png`: the master's map; green = true paths, one colour per robot = "
              "estimated paths, light blue = odometry constraints, magenta = loop closures, "
              "black ticks = submap origins.", ""]
    return "\n".join(lines)


def write_outputs(r: dict[str, Any], run_dir: Path, scenario, summaries: dict, final,
                  raw_map: bytes | None, master: str) -> None:
    from agent.mapbuilder.builder.outputs import encode_png

    (run_dir / "report.json").write_text(json.dumps(r, indent=2, default=str))
    (run_dir / "report.md").write_text(markdown(r))
    gmap = _map_or_none(raw_map)
    if gmap is not None:
        from agent.mapbuilder.builder.outputs import write_npz

        write_npz(gmap, run_dir / "map.npz")
        from agent.sim import FleetSimulator

        gt = FleetSimulator(scenario, seed=r["seed"]).ground_truth
        img = draw_map(gmap, gt, summaries, final.graphs.get(master))
        (run_dir / "map.png").write_bytes(encode_png(img))
