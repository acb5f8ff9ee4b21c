"""The builder part of ``bench scale`` alone: the same recorded fleet fed to the same GCS agent
(optimiser and matcher as in the bench), then incremental and full map builds at one submap
count, timed for this tree's builder and, optionally, another builder package beside it.

``python -m benchmarks.scale_builder_probe [--submaps 3000] [--builds 20] [--old DIR]
[--profile PATH]``

``--old DIR``: a directory holding a package ``oldbuilder`` (a copy of an earlier
``agent/mapbuilder/builder`` with its imports renamed), timed on the same graph states in the
same run. Not a recorded benchmark: a probe for the builder's share of ``bench scale``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _cpu_ms(fn) -> tuple[float, object]:
    c0 = time.process_time()
    out = fn()
    return 1e3 * (time.process_time() - c0), out


def main(argv: list[str]) -> dict:
    from agent.mapbuilder.builder import BuilderOptions, MapBuilder
    from agent.runtime.codec import lockdown_message, match_message
    from agent.runtime.queries import render_map
    from benchmarks import scale_fleet
    from benchmarks.bench_scale import gcs_agent

    ap = argparse.ArgumentParser(prog="scale_builder_probe")
    ap.add_argument("--submaps", type=int, default=3000)
    ap.add_argument("--builds", type=int, default=20)
    ap.add_argument("--build-every", type=int, default=5)
    ap.add_argument("--match-every", type=int, default=20)
    ap.add_argument("--old", type=Path, default=None)
    ap.add_argument("--profile", type=Path, default=None)
    ap.add_argument("--dump", type=Path, default=None,
                    help="pickle each build's (submaps, poses) here, for --replay")
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "scale")
    a = ap.parse_args(argv)
    path, rec = scale_fleet.recorded(scale_fleet.FleetOptions(), a.cache)
    agent = gcs_agent(Path(tempfile.mkdtemp(prefix="probe-")) / "gcs.sqlite", rec["fleet"])
    builders = {"new": MapBuilder(BuilderOptions())}
    if a.old is not None:
        sys.path.insert(0, str(a.old))
        old = importlib.import_module("oldbuilder")
        builders["old"] = old.MapBuilder(old.BuilderOptions())
    records = scale_fleet.read(path)
    pending = next(records, None)
    t, cycle, builds = 0.0, 0, 0
    times: dict[str, list[float]] = {k: [] for k in builders}
    fused: dict[str, list[int]] = {k: [] for k in builders}
    prof = None
    states: list = []
    t0 = time.perf_counter()
    while builds <= a.builds and pending is not None:
        t += 1.0
        cycle += 1
        while pending is not None and pending[0] <= t:
            agent._on_sample(pending[1], pending[2])
            pending = next(records, None)
        res = agent.cycle.step(t, match=False)
        for sid, pose, epoch in res.lockdowns:
            agent._emit(lockdown_message(agent.fleet, sid, pose, epoch, t), stamp=t)
        if cycle % a.match_every == 0:
            _, found = agent.cycle.match(agent.cycle.snapshot(), t)
            for tg, src, z, info, score in found:
                agent._emit(match_message(agent.fleet, agent.id, tg, src, z, info, score, t),
                            stamp=t)
        if len(agent.graph.submaps) < a.submaps or cycle % a.build_every:
            continue
        if builds == 1 and a.profile is not None:
            from pyinstrument import Profiler

            prof = Profiler()
        if a.dump is not None:
            states.append(_inputs(agent.graph))
        for name, b in builders.items():
            if prof is not None and name == "new":
                prof.start()
            ms, _ = _cpu_ms(lambda b=b: render_map(agent.graph, b))
            if prof is not None and name == "new":
                prof.stop()
            if builds:  # the first build of each is a full one (no frame yet)
                times[name].append(ms)
                fused[name].append(b.stats.tiles_fused)
        builds += 1
    if a.dump is not None:
        import pickle

        a.dump.write_bytes(pickle.dumps(states))
    if prof is not None:
        a.profile.write_text(prof.output_text(unicode=False, show_all=False))
    out = {"submaps": len(agent.graph.submaps), "robot_s": t, "wall_s": time.perf_counter() - t0,
           "load": os.getloadavg(), "backend": {k: b.backend for k, b in builders.items()}}
    new = builders["new"]
    inc = new.render(*_inputs(agent.graph))
    # the same frame drawn from scratch at the poses it was drawn at, over the same cells
    frame = new._frame
    drawn = {k: frame.drawn_poses[i] for i, k in enumerate(frame.ids)}
    x0, y0, x1, y1 = frame.region.bounds()
    eps = frame.region.resolution / 2
    ref = MapBuilder(BuilderOptions()).render({k: agent.graph.submaps[k] for k in drawn}, drawn,
                                              window=(x0 + eps, y0 + eps, x1 - eps, y1 - eps))
    same = np.allclose(ref.origin, inc.origin) and all(
        np.array_equal(getattr(inc, c), getattr(ref, c)) for c in "rgb")
    if not same:
        print("differ:", ref.origin, inc.origin, ref.submaps, inc.submaps, {
            c: int((getattr(inc, c) != getattr(ref, c)).sum()) for c in "rgb"
            if getattr(inc, c).shape == getattr(ref, c).shape}, file=sys.stderr)
    for name, b in builders.items():
        b.invalidate()
        full_ms, _ = _cpu_ms(lambda b=b: render_map(agent.graph, b))
        out[name] = {"incremental_ms_p50": float(np.median(times[name])),
                     "incremental_ms_p95": float(np.percentile(times[name], 95)),
                     "tiles_fused_p50": float(np.median(fused[name])),
                     "tiles_total": b.stats.tiles_total, "full_ms": full_ms,
                     "builds": len(times[name])}
    out["new"]["incremental_equals_full_at_drawn_poses"] = bool(same)
    return out


def _inputs(graph):
    poses = graph.poses()
    submaps = {sid: sm for sid, sm in graph.submaps.items() if sid in poses}
    return submaps, {sid: poses[sid] for sid in submaps}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:]), indent=1))
