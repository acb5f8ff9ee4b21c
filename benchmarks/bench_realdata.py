"""The wider real-data set with one profile: raw Intel and ACES, their degraded variants and
3-robot splits, and the eleven corrected keyframe logs at two odometry-noise levels over
several seeds, each also split into 3 robots (first level, first seed; docs/replay.md, "The
wider development set").

Per replay: the relations error (the shared Kümmerle relations on raw logs; neighbour and loop
pairs of the corrected poses on corrected logs), the aligned ATE (corrected logs), loop
closures accepted and wrong (more than 0.3 m or 3 deg from the reference; ``agent.eval.closures``),
whether all robots were joined, and data seconds per wall second. Writes one contact sheet of
every map (seed 0 of each configuration) under ``runs/``.

    magicmap bench realdata [--json] [--record] [--only NAME,...] [--seeds N]
                            [--levels moderate,hard] [--scans K] [--duration S] [--no-sheet]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent.eval.closures import judge_closures
from agent.eval.keyframe_relations import aligned_ate
from agent.eval.relations import read_relations, relations_error
from agent.io.carmen import read_carmen_arrays
from agent.io.corrected import clock_offset, read_corrected
from agent.io.degrade import DEGRADATIONS, degrade
from agent.replay.carmen_replay import replay_carmen
from agent.replay.corrected_replay import replay_corrected, score_corrected
from agent.replay.pipeline import ReplayResult
from benchmarks.common import machine

RAW = ["intel", "aces"]
CORRECTED = ["acapulco", "aces", "belgioioso", "edmonton", "fhw", "freiburg-101",
             "freiburg-campus", "infinite-corridor", "intel", "orebro", "seattle"]
LEVELS = ["moderate", "hard"]
TILE = 480


def datasets_dir() -> Path:
    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "datasets"


def corrected_log_path(log: str, prog: str = "bench realdata") -> Path:
    """The corrected keyframe log of ``log`` (``acapulco``, ``intel``, ...); FileNotFoundError
    (naming ``prog``) where the shared datasets lack it."""
    path = datasets_dir() / "carmen_corrected" / f"{log}-corrected.log.gz"
    if not path.exists():
        raise FileNotFoundError(f"{prog}: {path} missing (../shared/datasets/)")
    return path


@dataclasses.dataclass(frozen=True)
class Job:
    name: str
    """Log name as the tables show it: ``intel``, ``intel/drop_half``, ``orebro-corrected``."""
    log: str
    kind: str
    """``raw`` or ``corrected``."""
    level: str | None = None
    """Odometry noise (corrected) or degradation (raw); None for the raw log as recorded."""
    seed: int = 0
    robots: int = 1


def jobs(only: list[str] | None, seeds: int, levels: list[str], robots: int = 3,
         first_seed: int = 0) -> list[Job]:
    """Every replay of the set, in table order; ``only`` keeps the jobs whose log or name is
    listed (``intel`` keeps the raw Intel log and its variants, ``intel-corrected`` the
    corrected one)."""
    out = []
    for log in RAW:
        out.append(Job(log, log, "raw"))
        out += [Job(f"{log}/{d}", log, "raw", level=d) for d in DEGRADATIONS]
        out.append(Job(f"{log}/{robots} robots", log, "raw", robots=robots))
    for log in CORRECTED:
        name = f"{log}-corrected"
        out += [Job(name, log, "corrected", level=lv, seed=s) for lv in levels
                for s in range(first_seed, first_seed + seeds)]
        # joins beyond Intel and ACES: each environment cut into robots (first seed, the
        # first level)
        out.append(Job(f"{name}/{robots} robots", log, "corrected", level=levels[0],
                       seed=first_seed, robots=robots))
    if only:
        out = [j for j in out if j.name in only or j.name.split("/")[0] in only
               or (j.kind == "raw" and j.log in only)]
    return out


def _closure_summary(v) -> dict[str, Any]:
    split = v.split()
    out = {"closures_accepted": v.accepted, "closures_wrong": v.wrong,
           "closures_judged": v.judged,
           "closures_wrong_relations": split["wrong_relations"],
           "closures_judged_relations": split["judged_relations"]}
    if v.judged:
        wrong = v.wrong_mask()
        out["closure_err_max_m"] = float(v.trans_err.max())
        out["closure_err_max_deg"] = float(np.degrees(v.rot_err.max()))
        out["wrong_closure_errors"] = [[round(float(t), 3), round(float(np.degrees(r)), 2)]
                                       for t, r in zip(v.trans_err[wrong], v.rot_err[wrong],
                                                       strict=True)]
    return out


def raw_reference(log: str, cache: dict) -> tuple[np.ndarray, np.ndarray]:
    """Reference poses for the raw log ``log``: its corrected keyframes (``{log}-corrected``)
    at the raw scans' stamps (``clock_offset``)."""
    if log not in cache:
        corr = read_corrected(corrected_log_path(log))
        raw = np.sort(read_carmen_arrays(datasets_dir() / "carmen" / f"{log}.clf.gz")
                      ["scan_stamps"])
        _, idx = clock_offset(raw, corr.logged)
        ok = idx >= 0
        cache[log] = (raw[idx[ok]], corr.poses[ok])
    return cache[log]


def run_raw(job: Job, profile: str, duration: float | None, cache: dict
            ) -> tuple[dict, ReplayResult]:
    root = datasets_dir()
    path = root / "carmen" / f"{job.log}.clf.gz"
    rel_path = root / "relations" / f"{job.log}.relations"
    for p in (path, rel_path):
        if not p.exists():
            raise FileNotFoundError(f"bench realdata: {p} missing (../shared/datasets/)")
    transform = None
    if job.level is not None:
        def transform(readings, level=job.level, seed=job.seed):
            return degrade(readings, level, seed)
    w0, c0 = time.perf_counter(), time.process_time()
    rep = replay_carmen(path, robots=job.robots, profile=profile, duration=duration,
                        transform=transform)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    rel = read_relations(rel_path)
    err = relations_error(rep.result.stamps, rep.result.poses, rel)
    ref_stamps, ref_poses = raw_reference(job.log, cache)
    closures = judge_closures(rep.result, rel, ref_stamps, ref_poses)
    res = rep.result
    in_slice = ref_stamps <= res.stamps.max() + 1e-3
    ate = aligned_ate(res.stamps, res.poses, ref_stamps[in_slice], ref_poses[in_slice])
    row = {"trans_err_mean": err.trans_mean, "trans_err_std": err.trans_std,
           "rot_err_mean_deg": err.rot_mean_deg, "rot_err_std_deg": err.rot_std_deg,
           "relations": err.n, "relations_unmatched": err.unmatched, "ate_aligned_m": ate.rmse,
           **_closure_summary(closures), "joined": len(res.components) == 1,
           "data_s": rep.data_s, "wall_s": wall, "cpu_s": cpu, "scans": res.scans,
           "submaps": len(res.submaps)}
    return row, res


def run_corrected(job: Job, profile: str, scans: int | None, cache: dict
                  ) -> tuple[dict, ReplayResult]:
    path = corrected_log_path(job.log)
    if path not in cache:
        cache.clear()
        cache[path] = read_corrected(path)
    w0, c0 = time.perf_counter(), time.process_time()
    rep = replay_corrected(cache[path], level=job.level or "moderate", seed=job.seed,
                           robots=job.robots, profile=profile, scans=scans)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    sc = score_corrected(rep)
    res = rep.result
    row = {"trans_err_mean": sc.relations.trans_mean, "trans_err_std": sc.relations.trans_std,
           "rot_err_mean_deg": sc.relations.rot_mean_deg,
           "rot_err_std_deg": sc.relations.rot_std_deg, "relations": sc.relations.n,
           "relations_loops": sc.pairs.loops, "relations_unmatched": sc.relations.unmatched,
           "ate_aligned_m": sc.ate.rmse, **_closure_summary(sc.closures),
           "joined": len(res.components) == 1, "data_s": rep.data_s, "wall_s": wall,
           "cpu_s": cpu, "scans": res.scans, "submaps": len(res.submaps),
           "clock": rep.log.clock, "beams": rep.log.beams}
    return row, res


def thumbnail(res: ReplayResult, size: int = TILE) -> np.ndarray:
    """The replay's fused map (paths in red) shrunk to ``size`` x ``size`` RGB, walls kept
    (each output pixel is the darkest of its block)."""
    from agent.mapbuilder.builder import BuilderOptions, MapBuilder
    from agent.mapbuilder.builder.outputs import _world_to_pixel, map_image

    poses = res.graph.poses()
    xy = np.array([poses[k][:2] for k in res.submaps if k in poses])
    span = float(np.ptp(xy, axis=0).max()) + 60.0 if len(xy) else 60.0
    resolution = max(0.05, span / (size * 3))
    gmap = MapBuilder(BuilderOptions(resolution=resolution, blur_sigma_m=2 * resolution,
                                     use_gpu=True)).render(
        res.submaps, {k: poses[k] for k in res.submaps if k in poses})
    grey = map_image(gmap)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    pix = _world_to_pixel(gmap, res.poses[:, :2])
    ok = (pix[:, 0] >= 0) & (pix[:, 0] < img.shape[0]) & (pix[:, 1] >= 0) & \
        (pix[:, 1] < img.shape[1])
    img[pix[ok, 0], pix[ok, 1]] = (230, 25, 75)
    known = np.abs(grey.astype(np.int16) - 127) > 20
    if known.any():
        rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
        img = img[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    block = max(1, math.ceil(max(img.shape[:2]) / size))
    h, w = (math.ceil(img.shape[0] / block) * block, math.ceil(img.shape[1] / block) * block)
    pad = np.full((h, w, 3), 127, np.uint8)
    pad[:img.shape[0], :img.shape[1]] = img
    small = pad.reshape(h // block, block, w // block, block, 3).min(axis=(1, 3))
    tile = np.full((size, size, 3), 127, np.uint8)
    tile[:small.shape[0], :small.shape[1]] = small[:size, :size]
    return tile


def _tile_path(folder: Path, name: str) -> Path:
    return folder / ("".join(c if c.isalnum() or c in "-_" else "_" for c in name) + ".png")


def _write_tile(folder: Path, name: str, tile: np.ndarray) -> None:
    from agent.mapbuilder.builder.outputs import encode_png

    folder.mkdir(parents=True, exist_ok=True)
    _tile_path(folder, name).write_bytes(encode_png(tile))


def contact_sheet(tiles: list[np.ndarray], columns: int = 6) -> np.ndarray:
    rows = math.ceil(len(tiles) / columns)
    gap = 6
    sheet = np.full((rows * (TILE + gap), columns * (TILE + gap), 3), 60, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = r * (TILE + gap), c * (TILE + gap)
        sheet[y:y + TILE, x:x + TILE] = t
    return sheet


_CACHE: dict = {}
"""Per process: the raw logs' reference keyframes and the corrected logs read once."""


def _replay_job(job: Job, settings: tuple) -> tuple[dict, np.ndarray | None]:
    """One replay of the set (in a worker process): its table row and, for seed 0, the
    contact sheet's tile."""
    profile, duration, scans, sheet = settings
    if job.kind == "raw":
        row, res = run_raw(job, profile, duration, _CACHE.setdefault("raw", {}))
    else:
        row, res = run_corrected(job, profile, scans, _CACHE.setdefault("corrected", {}))
    cut = (f"first {duration:g} s" if job.kind == "raw" and duration else
           f"first {scans} keyframes" if job.kind == "corrected" and scans else None)
    row = {"name": job.name, "level": job.level, "seed": job.seed, "robots": job.robots,
           "slice": cut, **row, "speed": row["data_s"] / row["wall_s"],
           "load_avg": os.getloadavg()[0]}
    return row, (thumbnail(res) if sheet and job.seed == 0 else None)


@contextlib.contextmanager
def process_pool(jobs: int):
    """A process pool of ``jobs`` workers (None for one: everything in this process)."""
    if jobs <= 1:
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


def parse_levels(text: str, prog: str) -> list[str]:
    """The comma-separated noise levels of a ``--levels`` argument; SystemExit (naming
    ``prog``) on an unknown one."""
    levels = text.split(",")
    for lv in levels:
        if lv not in LEVELS:
            raise SystemExit(f"{prog}: unknown level {lv!r}; have {LEVELS}")
    return levels


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="bench realdata")
    ap.add_argument("--only", default=None,
                    help="comma-separated logs to run (intel, aces, orebro-corrected, "
                         "intel/drop_half, ...); default all")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per corrected log and level")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="corrected logs use seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--levels", default=",".join(LEVELS))
    ap.add_argument("--profile", default="carmen")
    ap.add_argument("--scans", type=int, default=None,
                    help="replay only the first K keyframes of each corrected log")
    ap.add_argument("--duration", type=float, default=None,
                    help="replay only the first S seconds of each raw log")
    ap.add_argument("--no-sheet", action="store_true", help="no contact sheet")
    ap.add_argument("--sheet", type=Path, default=Path("runs/realdata/contact_sheet.png"))
    ap.add_argument("--rows", type=Path, default=None,
                    help="also append each replay's row to this JSON-lines file as it ends")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="replays run side by side, one process each (default: one per core)")
    a = ap.parse_args(argv)
    only = a.only.split(",") if a.only else None
    levels = parse_levels(a.levels, "bench realdata")
    todo = jobs(only, a.seeds, levels, first_seed=a.first_seed)
    if not todo:
        raise SystemExit(f"bench realdata: --only {a.only} selects nothing")
    logs, tiles, names = [], [], []
    settings = (a.profile, a.duration, a.scans, not a.no_sheet)
    with process_pool(a.jobs) as pool:
        results = (pool.map(_replay_job, todo, [settings] * len(todo)) if pool is not None
                   else (_replay_job(job, settings) for job in todo))
        for job, (row, tile) in zip(todo, results, strict=True):
            logs.append(row)
            if a.rows is not None:
                import json

                a.rows.parent.mkdir(parents=True, exist_ok=True)
                with a.rows.open("a") as f:
                    f.write(json.dumps(row, default=float) + "\n")
            print(f"realdata: {job.name} {job.level or ''} seed {job.seed}: "
                  f"{row['trans_err_mean']:.4f} m {row['rot_err_mean_deg']:.3f} deg, closures "
                  f"{row['closures_accepted']} ({row['closures_wrong']} wrong), "
                  f"{row['speed']:.1f}x", file=sys.stderr, flush=True)
            if tile is not None:
                tiles.append(tile)
                names.append(f"{job.name} {job.level or ''}".strip())
                _write_tile(a.sheet.parent / "tiles", names[-1], tiles[-1])
    sheet = None
    if tiles:
        from agent.mapbuilder.builder.outputs import encode_png

        a.sheet.parent.mkdir(parents=True, exist_ok=True)
        a.sheet.write_bytes(encode_png(contact_sheet(tiles)))
        sheet = str(a.sheet)
    return {"machine": machine(), "profile": a.profile, "seeds": a.seeds, "levels": levels,
            "scans": a.scans, "duration": a.duration, "logs": logs, "sheet": sheet,
            "sheet_tiles": names, "jobs": a.jobs}


def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Profile `{result['profile']}` for every log, {result.get('jobs', 1)} replays side "
        "by side (one process each; `load` = 1-minute load average after the replay). "
        "Corrected logs: relations = neighbour and loop pairs of the corrected poses "
        "(loop pairs in brackets), ATE = rmse after the best rigid alignment, x real time "
        "against the logged or nominal clock (docs/replay.md). Raw logs: the Kümmerle "
        "relations; ATE and the closures no relation spans against the corrected keyframes "
        "of the same run (`carmen_corrected/`, on the raw clock; those keyframes are "
        "themselves 0.040 m / 0.66 deg from Intel's relations, so a closure they call wrong "
        "may not be), closures judged in brackets, wrong ones as judged by the relations "
        "in brackets. Wrong = more than 0.3 m or 3 deg from the reference.",
        "",
    ]
    loads = [r["load_avg"] for r in result["logs"]]
    if loads and max(loads) > 3:
        lines += [f"The machine's load average was {min(loads):.1f}-{max(loads):.1f} during "
                  "these replays (2 cores shared by several engineers): the x real time "
                  "figures are those of a crowded machine, not of the code; the CPU figure "
                  "(data seconds per CPU second of the replay's process) is the one that does "
                  "not depend on the others' load.", ""]
    groups: dict[str, list[dict]] = {}
    for r in result["logs"]:
        log = r["name"].split("/")[0]
        groups.setdefault(log, []).append(r)
    for log, rows in groups.items():
        lines += [f"### {log}", "",
                  "| replay | level | seed | robots | trans. (m) | rot. (deg) | relations | "
                  "ATE (m) | closures (judged) | wrong | joined | x real time (wall / CPU) "
                  "| load |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            rel = f"{r['relations']}" + (f" ({r['relations_loops']})" if "relations_loops" in r
                                         else "")
            lines.append(
                f"| {r['name']}{' (' + r['slice'] + ')' if r.get('slice') else ''} "
                f"| {r['level'] or '-'} | {r['seed']} | {r['robots']} "
                f"| {_f(r['trans_err_mean'], '.4f')} ± {_f(r['trans_err_std'], '.4f')} "
                f"| {_f(r['rot_err_mean_deg'], '.3f')} ± {_f(r['rot_err_std_deg'], '.3f')} "
                f"| {rel} | {_f(r['ate_aligned_m'], '.3f')} "
                f"| {r['closures_accepted']} ({r['closures_judged']}) | {_wrong(r)} "
                f"| {'yes' if r['joined'] else 'NO'} | {r['speed']:.1f} / "
                f"{r['data_s'] / max(r['cpu_s'], 1e-9):.1f} | {r['load_avg']:.1f} |")
        lines.append("")
    lines += _summary(result["logs"])
    if any(not r["joined"] for r in result["logs"]):
        lines += ["", "joined = NO: some robots were never joined; their components stay parked "
                  "10 km apart in the graph's frame, so the relations error across them is the "
                  "parking distance, not a mapping error."]
    if result.get("sheet"):
        lines += ["", f"Contact sheet (not committed): `{result['sheet']}`, {TILE} px tiles, "
                  "six per row, seed 0 of each configuration, red = the estimated path: "
                  + "; ".join(f"{k + 1} {n}" for k, n in enumerate(result["sheet_tiles"])) + "."]
    return "\n".join(lines) + "\n"


def _wrong(r: dict) -> str:
    """Wrong closures; on raw logs also how many of them the relations judged wrong (the
    corrected keyframes are a looser reference: docs/replay.md)."""
    if r["name"].endswith("-corrected") or "closures_wrong_relations" not in r:
        return str(r["closures_wrong"])
    return (f"{r['closures_wrong']} ({r['closures_wrong_relations']} of "
            f"{r['closures_judged_relations']} by relations)")


def _summary(logs: list[dict]) -> list[str]:
    """Corrected logs: mean over seeds per log and level."""
    rows: dict[tuple[str, str], list[dict]] = {}
    for r in logs:
        if r["name"].endswith("-corrected"):
            rows.setdefault((r["name"], r["level"]), []).append(r)
    if not rows:
        return []
    out = ["### corrected logs, mean over seeds", "",
           "| log | level | seeds | trans. (m) | rot. (deg) | ATE (m) | wrong closures "
           "(of accepted) | x real time (CPU) |", "|---|---|---|---|---|---|---|---|"]
    for (name, level), rs in rows.items():
        out.append(
            f"| {name} | {level} | {len(rs)} | {np.mean([r['trans_err_mean'] for r in rs]):.4f} "
            f"| {np.mean([r['rot_err_mean_deg'] for r in rs]):.3f} "
            f"| {np.mean([r['ate_aligned_m'] for r in rs]):.3f} "
            f"| {sum(r['closures_wrong'] for r in rs)} ({sum(r['closures_accepted'] for r in rs)}) "
            f"| {np.mean([r['data_s'] / max(r['cpu_s'], 1e-9) for r in rs]):.1f} |")
    return out
