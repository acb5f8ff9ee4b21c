"""Replays of slices of several corrected environments (not only Intel and ACES), scored
against the corrected poses; and the realdata bench's command on a tiny slice.

Bounds sit just above the figures measured on 2026-12-25 (carmen profile, seed 0; the lattice
search of ``prior_search`` on, the reference rebuilt after ``rebuild_distance``; the odometry
noise of a turn following the turn, not its chord; far returns as partners of scans far
apart); wrong
closures may not exceed what was measured then. The whole logs' figures are the benchmark's
(``magicmap bench realdata``, docs/BENCHMARKS.md).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import main
from agent.replay.corrected_replay import corrected_streams, replay_corrected, score_corrected
from agent.sensors import LaserScan, Odometry
from tests.support.datasets import corrected_path

# name, level, keyframes, measured (trans m, rot deg, ATE m, wrong closures),
# bound (trans, rot, ATE)
SLICES = [
    ("seattle", "moderate", 120, (0.0197, 0.221, 0.043, 0), (0.022, 0.25, 0.048)),
    ("freiburg-101", "moderate", 120, (0.0254, 0.226, 0.027, 0), (0.028, 0.25, 0.030)),
    ("belgioioso", "moderate", 150, (0.0231, 0.294, 0.042, 0), (0.026, 0.33, 0.047)),
    ("acapulco", "moderate", 150, (0.0402, 0.301, 0.082, 0), (0.045, 0.34, 0.091)),
    ("edmonton", "moderate", 120, (0.0445, 0.339, 0.138, 0), (0.049, 0.38, 0.152)),
    ("fhw", "hard", 120, (0.0488, 0.883, 0.110, 0), (0.054, 0.98, 0.122)),
]


@pytest.mark.slow
@pytest.mark.parametrize("name,level,scans,measured,bound", SLICES,
                         ids=[f"{s[0]}-{s[1]}" for s in SLICES])
def test_corrected_slice_under_bound(datasets, name, level, scans, measured, bound) -> None:
    rep = replay_corrected(corrected_path(datasets, name), level=level, seed=0, scans=scans)
    res = rep.result
    assert res.scans == scans and np.isfinite(res.poses).all()
    sc = score_corrected(rep)
    assert sc.relations.n == len(sc.pairs) >= scans - 1
    assert sc.relations.trans_mean < bound[0], sc.relations.summary()
    assert sc.relations.rot_mean_deg < bound[1], sc.relations.summary()
    assert sc.ate.rmse < bound[2], sc.ate.summary()
    assert sc.closures.wrong <= measured[3], (sc.closures.trans_err, sc.closures.rot_err)


def test_streams_split_into_robots_in_their_own_frames(datasets) -> None:
    from agent.io.corrected import read_corrected
    from agent.replay.corrected_replay import cut

    log = cut(read_corrected(corrected_path(datasets, "orebro")), 90)
    one = corrected_streams(log, "moderate", 5)
    again = corrected_streams(log, "moderate", 5)
    assert [r.pose for r in one[0].readings if isinstance(r, Odometry)] == \
        [r.pose for r in again[0].readings if isinstance(r, Odometry)]
    three = corrected_streams(log, "moderate", 5, robots=3)
    assert [s.robot for s in three] == ["r1", "r2", "r3"]
    for s in three:
        first = next(r for r in s.readings if isinstance(r, Odometry))
        assert np.allclose(first.pose, 0.0, atol=1e-9)
    assert sum(isinstance(r, LaserScan) for s in three for r in s.readings) == 90


@pytest.mark.slow
def test_bench_realdata_command_json(datasets, capsys, tmp_path) -> None:
    corrected_path(datasets, "orebro")
    rc = main(["bench", "realdata", "--json", "--only", "orebro-corrected", "--seeds", "1",
               "--levels", "moderate", "--scans", "40", "--sheet",
               str(tmp_path / "sheet.png")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    row, split = out["logs"]
    for r in (row, split):
        for key in ("name", "level", "seed", "robots", "trans_err_mean", "rot_err_mean_deg",
                    "ate_aligned_m", "closures_accepted", "closures_wrong", "joined", "speed"):
            assert key in r, key
        assert r["trans_err_mean"] > 0 and r["ate_aligned_m"] > 0 and r["speed"] > 0
    assert (row["name"], row["level"], row["seed"], row["robots"]) == \
        ("orebro-corrected", "moderate", 0, 1)
    assert (split["name"], split["level"], split["seed"], split["robots"]) == \
        ("orebro-corrected/3 robots", "moderate", 0, 3)
    assert (tmp_path / "sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
