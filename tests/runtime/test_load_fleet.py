"""Load, CI size: 20 simulated robots (the real runtime with synthetic routes instead of
front-ends, see ``deploy.netns.load``) and the GCS as 21 processes on one machine: memory stays
bounded, every agent's cycle keeps its rate, and nothing is lost. The 10-minute version is
``magicmap bench faults --load``."""

from __future__ import annotations

import pytest

from tests.support.netns_support import ROOT  # noqa: F401 - puts the repository root on sys.path

pytestmark = pytest.mark.slow


def test_twenty_robots_and_gcs_keep_up(tmp_path):
    from deploy.netns.load import LoadOptions, run_load

    # 40 kbit/s per agent: the grids drain within seconds of the routes' end (the 10-minute
    # benchmark runs the routes' own ~15 kbit/s at 20 kbit/s); the default 30 s to start
    opts = LoadOptions(robots=20, duration_s=20.0, scale=1.0, budget_bps=40_000.0,
                       settle_s=120.0, wall_limit_s=175.0)
    r = run_load(opts, tmp_path)
    assert not r["started_late"], f"agents up after the routes began: {r['started_late']}"
    assert r["nothing_lost"], r["missing"]
    assert r["same_items_seen_live"]  # every agent's digest matched before the settle ran out
    # every store holds every item at its last revision within the 30 s of the end
    assert r["delivery_after_end_s"] is not None and r["delivery_after_end_s"] <= 30.0, r
    assert r["closed_submaps"] >= 20 * 2
    assert r["cycle_rate_min"] >= 0.7, {a: c for a, c in r["cycles"].items()
                                        if c["cycles"] < 0.7 * c["expected"]}
    # bounded: every process stays under 1 GiB (the interpreter, NumPy, SciPy and Zenoh alone
    # take ~0.5 GB here); in a run this short, lazy start-up work outweighs the map's growth,
    # which the 10-minute benchmark measures
    assert r["robot_rss_max_mb"] < 1024 and r["gcs_rss_mb"]["max_mb"] < 1024, r["memory"]
    print(f"\nload (CI): {r['robots']} robots + gcs, {r['robot_seconds']:.0f} s robot time in "
          f"{r['wall_s']:.0f} s wall; {r['closed_submaps']} closed submaps, nothing lost; "
          f"cycle rate min {r['cycle_rate_min']:.2f}; gcs RSS max {r['gcs_rss_mb']['max_mb']:.0f}"
          f" MB, robots max {r['robot_rss_max_mb']:.0f} MB; every store complete "
          f"{r['delivery_after_end_s']:.1f} s after the end")
