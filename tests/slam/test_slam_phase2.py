"""Done-when check of the front-end on the simulator's ``phase2`` showground.

One robot drives 50 s (about a dozen 4 m submaps) among stables, yards, other robots and moving
objects. Its closed submaps, overlaid at their true origins, must draw the walls where the
ground-truth raster has them and as sharply (precision and recall of occupied cells, and about
as many occupied cells as the true walls they cover), far better than the same submaps placed
by raw odometry.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from agent.eval.map_quality import map_quality
from agent.geometry import compose, relative
from agent.sensors import LaserScan, Odometry
from agent.sim import FleetSimulator, load_scenario
from agent.slam import LocalSlam, OdometryConstraint, SubmapClosed
from agent.slam.overlay import overlay_occupied

ROBOT = "r2"


@pytest.fixture(scope="module")
def phase2_run():
    sc = load_scenario("phase2", seed=0)
    sim = FleetSimulator(sc, seed=0)
    gt = sim.ground_truth
    gt.seen[:] = False
    readings = list(sim.readings(ROBOT, 50.0))
    slam = LocalSlam(ROBOT, datum=sc.datum)
    true_origin, odo_origin, closed, errors = {}, {0: np.zeros(3)}, [], []
    odo = open_odo = open_stamp = None
    for rd in readings:
        if isinstance(rd, Odometry):
            odo = np.asarray(rd.pose)
        if isinstance(rd, LaserScan) and open_stamp is None:
            open_stamp, open_odo, true_origin[0] = rd.stamp, odo, gt.pose(ROBOT, rd.stamp)
        for ev in slam.add(rd):
            if isinstance(ev, OdometryConstraint):
                true_origin[ev.to.seq] = gt.pose(ROBOT, rd.stamp)
                odo_origin[ev.to.seq] = compose(odo_origin[ev.frm.seq], relative(open_odo, odo))
                truth = relative(gt.pose(ROBOT, open_stamp), gt.pose(ROBOT, rd.stamp))
                errors.append(relative(truth, ev.z))
                open_stamp, open_odo = rd.stamp, odo
            elif isinstance(ev, SubmapClosed):
                closed.append(ev.submap)
    stamps = np.array([r.stamp for r in readings if isinstance(r, LaserScan)])
    return gt, slam, closed, true_origin, odo_origin, np.asarray(errors), stamps


def _recall_mask(gt, stamps, max_range: float) -> np.ndarray:
    """Wall cells the robot's laser hit within the grid's range of its path."""
    path = gt.pose(ROBOT, stamps)[:, :2]
    rows, cols = np.nonzero(gt.seen)
    cells = np.stack([(cols + 0.5) * gt.resolution, (rows + 0.5) * gt.resolution], -1)
    d, _ = cKDTree(path).query(cells, distance_upper_bound=max_range)
    mask = np.zeros_like(gt.seen)
    mask[rows[np.isfinite(d)], cols[np.isfinite(d)]] = True
    return mask


@pytest.mark.slow
def test_phase2_chain_closes_every_four_metres_accurately(phase2_run) -> None:
    gt, slam, closed, true_origin, odo_origin, errors, stamps = phase2_run
    assert len(closed) >= 8
    trans = np.hypot(errors[:, 0], errors[:, 1])
    assert np.median(trans) < 0.02, trans
    assert np.degrees(np.median(np.abs(errors[:, 2]))) < 0.2


@pytest.mark.slow
def test_phase2_submaps_at_true_poses_draw_sharp_walls(phase2_run) -> None:
    gt, slam, closed, true_origin, odo_origin, errors, stamps = phase2_run
    res = gt.resolution
    mask = _recall_mask(gt, stamps, slam.options.grid.max_range)
    est = overlay_occupied([(s, true_origin[s.id.seq]) for s in closed], gt.occupancy.shape,
                           gt.origin, res)
    q = map_quality(est, gt.origin, res, gt.occupancy, res, gt.origin, tolerance=0.1,
                    truth_mask=mask)
    assert q.precision > 0.97, q.summary()
    assert q.recall > 0.75, q.summary()
    # sharp: each submap has about as many occupied cells as the true wall cells it covers (a
    # smeared or doubled wall would have two or three times as many). Counted per submap, since
    # the union of several submaps, each rotated onto the raster, aliases walls a cell wider.
    walls = gt.occupancy >= 192
    drawn = covered = 0
    for s in closed:
        one = overlay_occupied([(s, true_origin[s.id.seq])], walls.shape, gt.origin, res)
        drawn += int(one.sum())
        covered += int((walls & binary_dilation(one, iterations=1)).sum())
    assert drawn <= 1.25 * covered, (drawn, covered)

    start = true_origin[0]
    odo = overlay_occupied([(s, compose(start, odo_origin[s.id.seq])) for s in closed],
                           gt.occupancy.shape, gt.origin, res)
    q_odo = map_quality(odo, gt.origin, res, gt.occupancy, res, gt.origin, tolerance=0.1,
                        truth_mask=mask)
    assert q_odo.precision < q.precision - 0.2, (q_odo.summary(), q.summary())
