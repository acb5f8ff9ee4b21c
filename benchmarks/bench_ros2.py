"""ROS 2 interoperability (issue 18): bags, map output and live input, each beside a baseline
measured in the same run.

- ``bag``: Intel converted to MCAP and replayed (its float32 angles restored by
  ``exact_angle``, its odometry yaw by ``exact_yaw``), beside the CARMEN path (the baseline)
  and two controls, the CARMEN path given the raw float32 angles or its odometry yaw through a
  quaternion unrestored (how much each rounding alone moves the figures).
- ``map``: a 200 m x 160 m map at 10 cm (2000 x 1600 cells) published on ``/map``
  (OccupancyGrid conversion, CDR, Zenoh put, tile updates), beside the agent's own raw map
  reply of the same map (``magicmap query map --format raw``); and a subscriber's receipt.
- ``late``: a subscriber that joins after the map was sent, time to the latest map, beside a
  subscriber already there.
- ``live``: a stand-in robot publishing an Intel slice live (rmw_zenoh keys, CDR, attachment)
  to an agent with ``sensors.source = "ros2"``: scan sample to updated pose at 10 Hz, and what
  is dropped at 40 Hz scans + 100 Hz odometry + 100 Hz IMU; baseline: the same front-end's
  time per scan offline on the same scans.

    magicmap bench ros2 [--parts bag,map,late,live] [--bag-duration S] [--live-seconds S]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from benchmarks.common import machine

ROOT = Path(__file__).resolve().parents[1]


def _datasets() -> Path:
    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


# ---------------------------------------------------------------- bag
def _same_reading(a: Any, b: Any) -> bool:
    """Two readings equal field for field (arrays element for element)."""
    if type(a) is not type(b):
        return False
    fa, fb = dataclasses.asdict(a), dataclasses.asdict(b)
    return fa.keys() == fb.keys() and all(
        np.array_equal(fa[k], fb[k]) if isinstance(fa[k], np.ndarray) else fa[k] == fb[k]
        for k in fa)


def bench_bag(duration: float | None) -> dict[str, Any]:
    from agent.io.carmen import read_carmen
    from agent.replay.carmen_replay import replay_carmen, score
    from agent.replay.pipeline import ReplayPipeline, RobotStream
    from agent.replay.profile import load_profile
    from agent.ros2.bags import read_bag, write_bag
    from agent.ros2.messages import euler, quaternion
    from agent.ros2.replay import replay_bag
    from agent.sensors import LaserScan, Odometry

    log = _datasets() / "carmen" / "intel.clf.gz"
    rel = _datasets() / "relations" / "intel.relations"
    out: dict[str, Any] = {"duration": duration}
    with tempfile.TemporaryDirectory() as tmp:
        readings = list(read_carmen(log))
        if duration is not None:
            readings = [r for r in readings if r.stamp < readings[0].stamp + duration]
        t0 = time.perf_counter()
        write_bag(readings, Path(tmp) / "intel", storage="mcap")
        out["convert_s"] = time.perf_counter() - t0
        back = list(read_bag(Path(tmp) / "intel"))
        out["readings"] = len(readings)
        out["readings_equal"] = sum(_same_reading(a, b)
                                    for a, b in zip(readings, back, strict=False))

        def scored(fn) -> dict[str, Any]:
            w0, c0 = time.perf_counter(), time.process_time()
            rep = fn()
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            e = score(rep, rel)
            data_s = rep.data_s
            return {"trans": e.trans_mean, "rot_deg": e.rot_mean_deg, "relations": e.n,
                    "wall_s": wall, "cpu_s": cpu, "speed_wall": data_s / wall,
                    "speed_cpu": data_s / cpu, "closures": rep.result.loop_closures}

        out["carmen"] = scored(lambda: replay_carmen(log, duration=duration))
        out["bag"] = scored(lambda: replay_bag(Path(tmp) / "intel"))
        data_s = readings[-1].stamp - readings[0].stamp

        def replayed(changed: list) -> Any:
            """The CARMEN readings, changed, through the same pipeline as the bag."""
            result = ReplayPipeline(load_profile("carmen")).run([RobotStream("r1", changed)])
            return SimpleNamespace(result=result, data_s=data_s)

        f32 = [dataclasses.replace(r, angle_min=float(np.float32(r.angle_min)),
                                   angle_increment=float(np.float32(r.angle_increment)))
               if isinstance(r, LaserScan) else r for r in readings]
        out["carmen_f32"] = scored(lambda: replayed(f32))
        # the bag's one remaining difference: odometry yaw through a quaternion and back
        quat = [dataclasses.replace(r, pose=(r.pose[0], r.pose[1],
                                             euler(quaternion(r.pose[2]))[2]))
                if isinstance(r, Odometry) else r for r in readings]
        out["carmen_quat"] = scored(lambda: replayed(quat))
    return out


# ---------------------------------------------------------------- map and late joiner
def _big_map() -> tuple[np.ndarray, tuple[float, float], float]:
    from protocol.submap import UNKNOWN

    rng = np.random.default_rng(1)
    r = np.full((1600, 2000), UNKNOWN, dtype=np.uint8)
    r[100:1500, 100:1900] = rng.choice(np.array([0, 20, 230, 255], np.uint8), (1400, 1800),
                                       p=[0.6, 0.2, 0.1, 0.1])
    return r, (-100.0, -80.0), 0.1


def bench_map(repeats: int = 7) -> dict[str, Any]:
    from agent.mapbuilder.builder import GlobalMap
    from agent.ros2.node import RosNode, open_session
    from agent.ros2.output import FleetOutput
    from agent.ros2.types import OCCUPANCY_GRID
    from agent.runtime.queries import map_reply

    r, origin, res = _big_map()
    gmap = GlobalMap(r=r, g=r, b=r, origin=origin, resolution=res)
    port = _free_port()
    a = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        out = FleetOutput(RosNode(a, 0, "/", "bench"))
        got: list[float] = []
        cv = threading.Condition()

        def on(data, att, key) -> None:
            with cv:
                got.append(time.perf_counter())
                cv.notify_all()

        RosNode(b, 0, "/", "viewer").subscribe("/map", OCCUPANCY_GRID, on)
        time.sleep(1.0)
        publish, deliver, parts, base = [], [], [], []
        for k in range(repeats):
            rk = r.copy()
            rk[200 + 10 * k: 220 + 10 * k, 300:500] = 255  # a few tiles change each time
            n = len(got)
            t0 = time.perf_counter()
            parts.append(out.publish_map(rk, origin, res, float(k)))
            publish.append(time.perf_counter() - t0)
            with cv:
                cv.wait_for(lambda n=n: len(got) > n, timeout=10.0)
            if len(got) > n:
                deliver.append(got[-1] - t0)
            t0 = time.perf_counter()
            map_reply(dataclasses.replace(gmap, r=rk), {"format": "raw", "channel": "r"})
            base.append(time.perf_counter() - t0)
        return {"cells": int(r.size), "publish_s": statistics.median(publish),
                "publish_max_s": max(publish), "delivered_s": statistics.median(deliver),
                "convert_s": statistics.median(p["convert_s"] for p in parts),
                "put_s": statistics.median(p["map_put_s"] for p in parts),
                "updates_s": statistics.median(p["updates_s"] for p in parts),
                "updates_per_map": out.updates / max(out.maps - 1, 1),
                "baseline_raw_reply_s": statistics.median(base), "repeats": repeats}
    finally:
        b.close()
        a.close()


def bench_late(repeats: int = 5) -> dict[str, Any]:
    from agent.ros2.node import RosNode, open_session
    from agent.ros2.output import FleetOutput
    from agent.ros2.types import OCCUPANCY_GRID

    r, origin, res = _big_map()
    port = _free_port()
    a = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        out = FleetOutput(RosNode(a, 0, "/", "bench"))
        viewer = RosNode(b, 0, "/", "viewer")
        live: list[float] = []
        viewer.subscribe("/map", OCCUPANCY_GRID, lambda d, at, k: live.append(time.perf_counter()),
                         latched=True)
        time.sleep(1.0)
        late, present = [], []
        for k in range(repeats):
            t0 = time.perf_counter()
            out.publish_map(r, origin, res, float(k))
            while len(live) <= k and time.perf_counter() - t0 < 10:
                time.sleep(0.001)
            present.append(live[-1] - t0)
            done = threading.Event()
            t1 = time.perf_counter()
            sub = viewer.subscribe("/map", OCCUPANCY_GRID, lambda d, at, key, e=done: e.set(),
                                   latched=True)
            done.wait(10.0)
            late.append(time.perf_counter() - t1 if done.is_set() else float("inf"))
            sub.close()
            viewer.endpoints.remove(sub)
        return {"late_s": statistics.median(late), "late_max_s": max(late),
                "present_s": statistics.median(present), "repeats": repeats}
    finally:
        b.close()
        a.close()


# ---------------------------------------------------------------- live input
def live_stream(seconds: float, scan_hz: float, odom_hz: float = 100.0,
                imu_hz: float = 100.0) -> list:
    """An Intel slice as a robot at ``scan_hz`` scans with ``odom_hz`` odometry and
    ``imu_hz`` IMU (interpolated from its odometry) would give it, stamps in play seconds."""
    from agent.io.carmen import read_carmen
    from agent.sensors import Imu, LaserScan, Odometry

    log_rate = 13631 / 2691.3  # Intel's scans per second
    speed = scan_hz / log_rate
    first, scans, odo = None, [], []
    for r in read_carmen(_datasets() / "carmen" / "intel.clf.gz"):
        first = r.stamp if first is None else first
        if r.stamp >= first + seconds * speed:
            break
        (scans if isinstance(r, LaserScan) else odo).append(r)
    t = np.array([o.stamp for o in odo])
    p = np.array([o.pose for o in odo])
    th = np.unwrap(p[:, 2])
    out: list = [dataclasses.replace(s, stamp=(s.stamp - first) / speed) for s in scans]
    end = (t[-1] - first) / speed
    for k in range(int(end * odom_hz) + 2):  # one past the last scan
        tau = k / odom_hz
        tl = first + tau * speed
        out.append(Odometry(tau, (float(np.interp(tl, t, p[:, 0])),
                                  float(np.interp(tl, t, p[:, 1])),
                                  float(np.angle(np.exp(1j * np.interp(tl, t, th)))))))
    rate = np.gradient(th, t) * speed
    for k in range(int(end * imu_hz) + 2):
        tau = k / imu_hz
        out.append(Imu(tau, float(np.interp(first + tau * speed, t, rate)), 0.0, 0.0))
    out.sort(key=lambda r: (r.stamp, 0 if isinstance(r, Odometry) else 1))
    return out


def bench_live(seconds: float, scan_hz: float) -> dict[str, Any]:
    from agent.config import parse_config
    from agent.ros2.node import RosNode, open_session
    from agent.ros2.player import play
    from agent.runtime.agent import Agent
    from agent.runtime.sensing import make_front_end
    from agent.sensors import LaserScan

    readings = live_stream(seconds, scan_hz)
    router_port, fleet_port = _free_port(), _free_port()
    router = open_session(connect=[], listen=[f"tcp/127.0.0.1:{router_port}"], mode="router")
    to_router = [f"tcp/127.0.0.1:{router_port}"]
    tmp = tempfile.TemporaryDirectory()
    cfg = parse_config({
        "fleet": {"name": f"b{os.getpid()}"}, "agent": {"id": "r1", "role": "robot"},
        "sensors": {"source": "ros2"}, "security": {"insecure": True},
        "ros2": {"connect": to_router, "end_after_idle_s": 2.0},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{fleet_port}"], "multicast_scouting": False},
        "store": {"path": str(Path(tmp.name) / "r1.sqlite")}})
    # baseline: the agent's own front-end (its profile, re-stamper included), offline, on the
    # same readings
    slam, restamper = make_front_end(cfg, 0)
    per_scan = []
    for rd in readings:
        t0 = time.perf_counter()
        for r in restamper.push(rd) if restamper is not None else [rd]:
            slam.add(r)
        if isinstance(rd, LaserScan):
            per_scan.append(time.perf_counter() - t0)
    agent = Agent(cfg)
    loop = asyncio.new_event_loop()
    runner = threading.Thread(target=lambda: loop.run_until_complete(agent.run()), daemon=True)
    robot = open_session(connect=to_router)
    try:
        runner.start()
        end = time.monotonic() + 60
        while agent.ros2_source is None or agent.ros2_source.node is None:
            if time.monotonic() > end:
                raise RuntimeError("the agent's live source never started")
            time.sleep(0.1)
        time.sleep(2.0)  # its subscriptions reach the router
        sent = play(RosNode(robot, 0, "/", "standin"), readings, speed=1.0)
        end = time.monotonic() + 120
        while not agent.sensors_done and time.monotonic() < end:
            time.sleep(0.2)
        st = agent.ros2_source.stats
        lat = st.latency_s
        return {"scan_hz": scan_hz, "seconds": seconds, "sent": sent,
                "released": dict(st.released), "dropped": dict(st.dropped),
                "latency_p50_s": _pct(lat, 50), "latency_p95_s": _pct(lat, 95),
                "latency_max_s": max(lat) if lat else float("nan"), "timed_scans": len(lat),
                "frontend_p50_s": _pct(per_scan, 50), "frontend_p95_s": _pct(per_scan, 95)}
    finally:
        loop.call_soon_threadsafe(agent.stop)
        runner.join(30)
        robot.close()
        router.close()
        tmp.cleanup()


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="bench ros2")
    ap.add_argument("--parts", default="map,late,live,bag")
    ap.add_argument("--bag-duration", type=float, default=None,
                    help="replay only the first S seconds of Intel (default: all of it)")
    ap.add_argument("--live-seconds", type=float, default=20.0)
    a = ap.parse_args(argv)
    parts = a.parts.split(",")
    out: dict[str, Any] = {"machine": machine(), "parts": parts}
    if "map" in parts:
        out["map"] = bench_map()
    if "late" in parts:
        out["late"] = bench_late()
    if "live" in parts:
        out["live"] = [bench_live(a.live_seconds, 10.0), bench_live(a.live_seconds, 40.0)]
    if "bag" in parts:
        out["bag"] = bench_bag(a.bag_duration)
    out["load_avg"] = os.getloadavg()[0]
    return out


def markdown(r: dict[str, Any]) -> str:
    lines = [f"1-minute load average at the end: {r['load_avg']:.1f} (the machine is shared).", ""]
    if "map" in r:
        m = r["map"]
        lines += [
            f"**/map publication**, {m['cells']:,} cells (200 m x 160 m at 10 cm), median of "
            f"{m['repeats']}, a few tiles changed each time:", "",
            "| what | ms |", "|---|---|",
            f"| publish_map (target <= 200 ms) | {m['publish_s'] * 1e3:.1f} "
            f"(max {m['publish_max_s'] * 1e3:.1f}) |",
            f"| of which OccupancyGrid conversion | {m['convert_s'] * 1e3:.1f} |",
            f"| of which CDR + Zenoh put | {m['put_s'] * 1e3:.1f} |",
            f"| of which tile updates ({m['updates_per_map']:.0f} per map) | "
            f"{m['updates_s'] * 1e3:.1f} |",
            f"| delivered to a subscriber (from the call) | {m['delivered_s'] * 1e3:.1f} |",
            f"| baseline: the agent's raw map reply of the same map | "
            f"{m['baseline_raw_reply_s'] * 1e3:.1f} |", ""]
    if "late" in r:
        lt = r["late"]
        lines += [
            f"**Late subscriber** (transient local), same map, median of {lt['repeats']}: "
            f"joins after the publication and has the latest map in "
            f"{lt['late_s'] * 1e3:.0f} ms (max {lt['late_max_s'] * 1e3:.0f}; target <= 1 s); "
            f"baseline, a subscriber already there: {lt['present_s'] * 1e3:.0f} ms.", ""]
    if "live" in r:
        lines += ["**Live input** (stand-in robot over a router on loopback, Intel slice; "
                  "latency = scan sample arrival to the front-end done with it):", "",
                  "| scans | sent scan / odom / imu | released | dropped | latency p50 / p95 / "
                  "max (ms) | baseline: front-end per scan offline p50 / p95 (ms) |",
                  "|---|---|---|---|---|---|"]
        for v in r["live"]:
            s = v["sent"]
            lines.append(
                f"| {v['scan_hz']:.0f} Hz, {v['seconds']:.0f} s | {s['scan']} / {s['odom']} / "
                f"{s['imu']} | {v['released']} | {v['dropped'] or 'none'} | "
                f"{v['latency_p50_s'] * 1e3:.1f} / {v['latency_p95_s'] * 1e3:.1f} / "
                f"{v['latency_max_s'] * 1e3:.1f} | {v['frontend_p50_s'] * 1e3:.1f} / "
                f"{v['frontend_p95_s'] * 1e3:.1f} |")
        lines.append("")
    if "bag" in r:
        b = r["bag"]
        span = "whole log" if b["duration"] is None else f"first {b['duration']:.0f} s"
        lines += [f"**Intel from an MCAP bag** ({span}; convert {b['convert_s']:.1f} s), "
                  "relations error:", "",
                  "| path | trans. (m) | rot. (deg) | relations | closures | x real time "
                  "(wall / CPU) |", "|---|---|---|---|---|---|"]
        for key, name in (("carmen", "CARMEN log (baseline, float64 angles)"),
                          ("bag", "MCAP bag (angles restored by exact_angle, odometry yaw by "
                                  "exact_yaw)"),
                          ("carmen_quat", "CARMEN log, odometry yaw through a quaternion, "
                                          "unrestored (control)"),
                          ("carmen_f32", "CARMEN log, raw float32 angles (control)")):
            v = b[key]
            lines.append(f"| {name} | {v['trans']:.4f} | {v['rot_deg']:.3f} | {v['relations']} "
                         f"| {v['closures']} | {v['speed_wall']:.1f} / {v['speed_cpu']:.1f} |")
        c, g = b["carmen"], b["bag"]
        lines += ["", f"Readings read back from the bag equal to the log's, field for field: "
                  f"{b['readings_equal']} of {b['readings']}.", "",
                  f"Bag vs CARMEN path: trans. {100 * (g['trans'] / c['trans'] - 1):+.1f} %,"
                  f" rot. {100 * (g['rot_deg'] / c['rot_deg'] - 1):+.1f} % (computed); bag vs "
                  f"the raw float32 control: trans. "
                  f"{100 * (g['trans'] / b['carmen_f32']['trans'] - 1):+.2f} %.", ""]
        q = b["carmen_quat"]
        lines += [f"Bag vs the unrestored quaternion control (odometry yaw within 1e-15 rad "
                  f"of the log's): trans. {100 * (g['trans'] / q['trans'] - 1):+.2f} %, rot. "
                  f"{100 * (g['rot_deg'] / q['rot_deg'] - 1):+.2f} % (computed): the "
                  "pipeline's sensitivity to a 1e-15 rad change of the odometry, which "
                  "exact_yaw keeps out of the bag path (docs/ros2.md).", ""]
    return "\n".join(lines)
