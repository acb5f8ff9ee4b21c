"""What a replay writes: the fused map (PNG, PGM + YAML) and the per-scan trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.mapbuilder.builder import BuilderOptions, MapBuilder
from agent.mapbuilder.builder.outputs import write_map_server, write_png
from agent.replay.pipeline import ReplayResult


def write_trajectory(result: ReplayResult, path: str | Path) -> Path:
    """One line per scan, in log-stamp order: ``timestamp x y theta`` (map frame)."""
    path = Path(path)
    order = np.argsort(result.stamps, kind="stable")
    rows = np.column_stack([result.stamps[order], result.poses[order]])
    np.savetxt(path, rows, fmt=["%.6f", "%.4f", "%.4f", "%.5f"],
               header="timestamp x y theta (map frame; m, m, rad)")
    return path


def write_map(result: ReplayResult, out_dir: str | Path, resolution: float | None = None,
              use_gpu: bool = True) -> list[Path]:
    """Fuse every submap at its optimised pose; write ``map.png`` (with the robots' paths)
    and ``map.pgm`` / ``map.yaml``. Returns the paths written."""
    out = Path(out_dir)
    res = resolution or next(iter(result.submaps.values())).resolution
    builder = MapBuilder(BuilderOptions(resolution=res, use_gpu=use_gpu))
    poses = result.graph.poses()
    gmap = builder.render(result.submaps, {k: poses[k] for k in result.submaps if k in poses})
    robots = np.array(result.robots)
    paths = {r: result.poses[robots == r][:, :2] for r in sorted(set(result.robots))}
    png = write_png(gmap, out / "map.png", trajectories=paths)
    pgm, yaml = write_map_server(gmap, out / "map")
    return [png, pgm, yaml]
