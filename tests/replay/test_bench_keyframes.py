"""``magicmap bench keyframes``: the front-end alone on corrected logs, scored step by step
against the corrected poses beside its own odometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import main
from agent.geometry import compose
from benchmarks.bench_keyframes import step_errors, submap_steps
from tests.support.datasets import corrected_path


def _path(n: int = 30) -> np.ndarray:
    k = np.arange(n, dtype=np.float64)
    return np.stack([0.5 * k, np.sin(0.2 * k), 0.05 * k], axis=-1)


def test_step_errors_ignore_the_frame_and_see_a_drift() -> None:
    truth = _path()
    pairs = np.stack([np.arange(0, 28, 4), np.arange(4, 32, 4)], axis=-1)[:-1]
    moved = compose(np.array([3.0, -2.0, 0.7]), truth)  # the same path in another frame
    e = step_errors(truth, moved, pairs)
    assert max(e.values()) < 1e-9
    # a heading drift of 0.01 rad per keyframe: 0.04 rad (2.29 deg) per 4-keyframe step
    steps = np.diff(truth, axis=0)
    drifted = np.vstack([truth[:1], truth[:1] + np.cumsum(steps, axis=0)])
    drifted[:, 2] += 0.01 * np.arange(len(truth))
    e = step_errors(truth, drifted, pairs)
    assert e["head_deg_mean"] == pytest.approx(np.degrees(0.04), rel=1e-9)
    assert e["head_deg_p50"] == pytest.approx(np.degrees(0.04), rel=1e-9)


def test_submap_steps_pair_the_first_scans_of_consecutive_submaps() -> None:
    index = np.array([0, 1, 2, 3, 4, 5, 6])
    submaps = ["a", "a", "a", "b", "b", "c", "c"]
    assert submap_steps(index, submaps).tolist() == [[0, 3], [3, 5]]


@pytest.mark.slow
def test_bench_keyframes_front_end_beats_its_odometry(datasets, capsys) -> None:
    corrected_path(datasets, "seattle")
    rc = main(["bench", "keyframes", "--json", "--only", "seattle", "--levels", "hard",
               "--scans", "80", "--jobs", "1"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["rows"]
    assert (row["name"], row["level"], row["seed"], row["scans"]) == \
        ("seattle-corrected", "hard", 0, 80)
    assert row["steps"] >= 10 and row["scans_per_cpu_s"] > 0
    fe, odo = row["frontend"], row["odometry"]
    # measured 2026-12-25 on the first 80 keyframes: heading p90 0.61 deg (odometry 13.3),
    # translation p50 2.6 cm (odometry 26.3)
    assert fe["head_deg_p90"] < 0.7 and fe["trans_cm_p50"] < 3.0
    assert odo["head_deg_p90"] > 5 * fe["head_deg_p90"]
    assert out["summary"]["head_deg_p90"]["ratio"] < 0.2
