"""Map quality: occupied-cell precision/recall and the feature mean linear error."""

from __future__ import annotations

import numpy as np
import pytest

from agent.eval.map_quality import feature_errors, map_quality
from agent.sim import load_scenario


@pytest.fixture(scope="module")
def world():
    return load_scenario("small").world


def test_the_truth_scores_perfectly(world):
    q = map_quality(world.occupancy, (0.0, 0.0), 0.1, world.occupancy)
    assert (q.precision, q.recall, q.f1) == (1.0, 1.0, 1.0)
    fe = feature_errors(world.occupancy, (0.0, 0.0), 0.1, world.occupancy, world.features)
    # A few features (a wall end in a long straight run) are ambiguous even in the truth.
    assert fe.found >= 0.8 * len(world.features) and fe.mean == 0.0


def test_a_shifted_map_loses_precision_beyond_the_tolerance(world):
    near = map_quality(world.occupancy, (0.1, 0.0), 0.1, world.occupancy, tolerance=0.2)
    far = map_quality(world.occupancy, (0.6, 0.0), 0.1, world.occupancy, tolerance=0.2)
    assert near.precision > 0.95 and near.recall > 0.95
    assert far.precision < 0.7 and far.recall < 0.7


def test_ghost_cells_hurt_precision_and_missing_walls_hurt_recall(world):
    est = world.occupancy.copy()
    free = np.argwhere(est == 0)
    rng = np.random.default_rng(0)
    ghosts = free[rng.choice(len(free), (est > 0).sum(), replace=False)]
    est[ghosts[:, 0], ghosts[:, 1]] = 255
    q = map_quality(est, (0, 0), 0.1, world.occupancy, tolerance=0.0)
    assert 0.45 < q.precision < 0.56 and q.recall == 1.0
    half = world.occupancy.copy()
    half[:, : half.shape[1] // 2] = 0
    q2 = map_quality(half, (0, 0), 0.1, world.occupancy)
    assert q2.precision == 1.0 and q2.recall < 0.7
    # Restricted to the true cells in the kept half, recall is whole again.
    mask = np.zeros_like(world.occupancy, dtype=bool)
    mask[:, half.shape[1] // 2 + 3:] = True
    assert map_quality(half, (0, 0), 0.1, world.occupancy, truth_mask=mask).recall == 1.0


def test_feature_error_measures_a_known_displacement(world):
    fe = feature_errors(world.occupancy, (0.5, -0.3), 0.1, world.occupancy, world.features)
    assert fe.found >= 0.8 * len(world.features)
    assert fe.mean == pytest.approx(np.hypot(0.5, 0.3), abs=0.06)


def test_clutter_beside_a_feature_does_not_pull_it_away(world):
    """A person's trail (a line of hits) near each corner: the zero-mean correlation and the
    ambiguity check keep every feature's error at zero or leave it unlocated, never wrong (a
    plain correlation misplaced 3 of these 192 cases by more than 10 cm)."""
    wrong = 0
    for fx, fy in world.features:
        r, c = int(fy / 0.1), int(fx / 0.1)
        for dr in (6, 8, -8):
            if not 0 <= r + dr < world.occupancy.shape[0]:
                continue
            est = world.occupancy.copy()
            est[r + dr, max(c - 15, 0):c + 15] = 255
            e = feature_errors(est, (0, 0), 0.1, world.occupancy, np.array([[fx, fy]]))
            wrong += bool(e.errors[0] > 0.1)
    assert wrong == 0


def test_features_missing_from_the_map_are_not_found(world):
    empty = np.zeros_like(world.occupancy)
    fe = feature_errors(empty, (0, 0), 0.1, world.occupancy, world.features)
    assert fe.found == 0 and np.isnan(fe.mean)
    # A coarser estimate grid (0.2 m) still finds the features where they are.
    coarse = world.occupancy[::2, ::2] | world.occupancy[1::2, 1::2]
    fe2 = feature_errors(coarse, (0, 0), 0.2, world.occupancy, world.features)
    assert fe2.found > 0.8 * len(world.features) and fe2.mean < 0.15
