"""The issue's done-when in CI size: a shortened small fleet (GCS + 3 robots as separate agent
processes over real loopback Zenoh on a shared simulated clock) reaches the end state - every
agent holds every item, every agent's submap poses agree with the master's within 5 cm - with
and without one robot's link cut mid-run.

Shortened means 40 s of robot time at 2.5x, at the agents' default send budget; the full-size
figures are measured by ``magicmap demo`` (docs/agent.md, docs/BENCHMARKS.md).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from agent.demo.demo import DemoOptions, run_demo

pytestmark = pytest.mark.slow

BUDGET_BPS = 60_000.0  # the agents' default (docs/agent.md)
# Two bounds per robot, so that neither can grow unseen (kbit per robot second mapped):
# - what it publishes (grids, metas, constraints, poses): the paper's ~10 kbit/s per robot.
#   Measured 8.8-9.5 clean and 8.4-9.7 with the dropout (2026-12-24, load 2-7), the robots'
#   matchers searching from their first pass on. (7.8-9.0 before: a robot's matcher was held
#   off for 4x its first pass, the GPU set-up, and often sat the whole run out; where it did
#   not, its redundant closures took r1 to 10.03 in CI and r3 to 11.2 here.)
# - resync (digest and item queries it sends, replies it serves): digest rounds while the
#   fleet settles (longer on a loaded machine), plus, after a dropout, the catch-up: each agent
#   that missed a robot's items fetches each of them once, so a robot serves at most what it
#   published while cut off (the dropped one: to every peer; the others: to the dropped one).
#   Measured 0.71-1.62 clean; with the dropout 1.2-4.1 (runs of 2026-12-23/24) and 7.25 for
#   r2 in CI on 2026-12-24 (a 53 s recovery: 42 digest replies, 3.0, and the catch-up's
#   grids, constraints and metas, 3.4), where its bound below is 10.9.
# The report's headline (their sum, docs/agent.md) had one bound for both: the loaded
# machine's longer settle read as 11+ kbit/s of "traffic" with the same bytes published.
PUBLISHED_KBIT = 10.0
RESYNC_KBIT_SETTLE = 2.5
DROPOUT = ("r2", 10.0, 25.0)


def resync_bound(r: dict, aid: str, dropout: tuple[str, float, float] | None) -> float:
    """Settle digests plus one copy per agent that missed them of what ``aid`` published
    while the link was down (kbit per robot second mapped)."""
    if dropout is None:
        return RESYNC_KBIT_SETTLE
    dropped, start_s, end_s = dropout
    copies = len(r["agents"]) - 1 if aid == dropped else 1
    fraction = (end_s - start_s) / r["robot_seconds"]
    return RESYNC_KBIT_SETTLE + copies * r["traffic"][aid]["published_kbit_per_s"] * fraction


def small_run(tmp_path: Path, faults: Path | None = None):
    return run_demo(DemoOptions(scenario="small", duration_s=40.0, scale=2.5, faults=faults,
                                run_dir=tmp_path / "run", budget_bps=BUDGET_BPS, settle_s=80.0,
                                wall_limit_s=240.0, progress=lambda s: None,
                                disagreement_after_s=None))


def check_end_state(r: dict, dropout: tuple[str, float, float] | None = None) -> None:
    seen = {k: r.get(k) for k in ("converged_at_s", "max_pose_disagreement_m", "submaps",
                                  "lockdowns", "closed_submaps_held", "sensors_finished_at_s",
                                  "exit_codes", "run_dir")}
    assert r["all_agents_complete"], r["missing_items"]
    assert r["max_pose_disagreement_m"] <= 0.05, seen
    held = r["closed_submaps_held"]
    assert len(set(held.values())) == 1 and min(held.values()) >= 6, seen
    assert r["submaps"] >= 6 and r["lockdowns"] > 0, seen
    assert r["converged_at_s"] is not None, seen
    for aid in ("r1", "r2", "r3"):
        t = r["traffic"][aid]
        assert t["published_kbit_per_s"] <= PUBLISHED_KBIT, (aid, t)
        resync = t["answered_kbit_per_s"] + t["query_kbit_per_s"]
        assert resync <= resync_bound(r, aid, dropout), (aid, resync, t)
    assert all(code == 0 for code in r["exit_codes"].values()), r["exit_codes"]
    assert all(not rejects for rejects in r["rejected_payloads"].values())


def test_small_fleet_reaches_the_end_state(tmp_path: Path) -> None:
    r = small_run(tmp_path)
    check_end_state(r)
    run = tmp_path / "run"
    assert json.loads((run / "report.json").read_text())["submaps"] == r["submaps"]
    assert (run / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "ATE vs ground truth" in (run / "report.md").read_text()
    # accuracy is the front-end's, matcher's and optimiser's to meet (the full demo reports
    # it); here the report must at least have measured it against ground truth
    # (a robot with no GPS fix yet and no loop closure is not placed by the master, so not
    # every robot need be in it after 40 s)
    assert r["ate_m"] is not None and math.isfinite(r["ate_m"]), r["ate_m"]
    assert r["ate_per_robot_m"] and all(math.isfinite(v) for v in r["ate_per_robot_m"].values())
    assert r["trajectory_placed_fraction"].keys() == {"r1", "r2", "r3"}


def test_small_fleet_recovers_from_a_dropout(tmp_path: Path) -> None:
    faults = tmp_path / "dropout.toml"
    agent, start_s, end_s = DROPOUT
    faults.write_text(f'seed = 1\n[[link_down]]\nagent = "{agent}"\nstart_s = {start_s}\n'
                      f'end_s = {end_s}\n')
    r = small_run(tmp_path, faults)
    check_end_state(r, DROPOUT)
    (rec,) = r["recovery"]
    assert rec["link_return_s"] == end_s
    assert rec["submaps_to_catch_up"] > 0, rec  # r2 mapped while cut off
    # Every submap r2 made while cut off reached every peer after the link returned. How long
    # that took (robot seconds, so wall-clock delays count scale-fold) is a figure of the
    # machine as much as of the system: `magicmap bench demo` measures it, this test does not.
    assert rec["recovered_after_s"] is not None, rec
