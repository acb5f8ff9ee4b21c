"""End-to-end replay of short slices of the real CARMEN logs, scored on the Kümmerle relations.

The whole pipeline runs (front-end, pose graph, matcher with validation, optimiser, builder);
the slices are short so the tests stay within the area's time budget: the full-log figures are
the benchmark's (``magicmap bench replay``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import main
from agent.replay.carmen_replay import replay_carmen, score


def _paths(datasets, name):
    log = datasets / "carmen" / f"{name}.clf.gz"
    rel = datasets / "relations" / f"{name}.relations"
    if not log.exists() or not rel.exists():
        pytest.fail(f"dataset files missing: {log} or {rel}", pytrace=False)
    return log, rel


@pytest.mark.slow
def test_intel_slice_error_under_bound(datasets) -> None:
    log, rel = _paths(datasets, "intel")
    rep = replay_carmen(log, duration=150.0)
    res = rep.result
    assert rep.report.ok, rep.report.summary()
    # every scan gets a pose, and each is finite
    assert res.scans == rep.log_scans > 600
    assert np.isfinite(res.poses).all()
    err = score(rep, rel)
    assert err.n >= 50
    # measured 0.0161 m / 0.150 deg (carmen profile, 2026-12-13); a slice has mostly short
    # relations (Graph Mapping's whole-log figure is 0.031 m / 1.3 deg)
    assert err.trans_mean < 0.025, err.summary()
    assert err.rot_mean_deg < 0.3, err.summary()


@pytest.mark.slow
def test_aces_slice_cli_outputs_and_error(datasets, tmp_path, capsys) -> None:
    log, rel = _paths(datasets, "aces")
    out = tmp_path / "aces"
    rc = main(["replay", str(log), "--relations", str(rel), "--duration", "150",
               "--out", str(out), "--json"])
    assert rc == 0
    captured = capsys.readouterr()
    fig = json.loads(captured.out)
    for key in ("trans_err_mean", "trans_err_std", "rot_err_mean_deg", "rot_err_std_deg",
                "data_s", "wall_s", "scans", "submaps", "loop_closures"):
        assert key in fig, key
    assert "scans" in captured.err  # the progress bar
    # measured 0.0348 m / 0.316 deg; with the EKF's registration gate on (the simulator's
    # default, off in the carmen profile) it was 0.0380 m / 0.463 deg
    assert fig["trans_err_mean"] < 0.045, fig
    assert fig["rot_err_mean_deg"] < 0.4, fig
    assert fig["submaps"] >= 3
    traj = np.loadtxt(out / "trajectory.txt")
    assert traj.shape == (fig["scans"], 4)
    assert np.all(np.diff(traj[:, 0]) >= 0)
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "map.pgm").read_bytes()[:2] == b"P5"
    assert "resolution:" in (out / "map.yaml").read_text()


def test_replay_rejects_missing_and_malformed_logs(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path / "nope.clf")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.clf"
    bad.write_text("ODOM 0 0 0 0 0 0 1.0 host 1.0\nFLASER 3 1.0 2.0\n")
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "line 2" in err


def test_replay_rejects_unknown_profile(datasets, capsys, tmp_path) -> None:
    log = tmp_path / "one.clf"
    log.write_text("ODOM 0 0 0 0 0 0 1.0 host 1.0\n")
    assert main(["replay", str(log), "--profile", "nonesuch"]) == 2
    assert "unknown replay profile" in capsys.readouterr().err
