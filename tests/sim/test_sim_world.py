"""World geometry, rasters, scenarios and routes."""

from __future__ import annotations

import numpy as np
import pytest

from agent.sim import SCENARIOS, load_scenario
from agent.sim.raycast import SegmentIndex, point_segment_distance
from agent.sim.routes import DriveOptions, Roadmap, Trajectory
from agent.sim.scenario import WorldBuilder
from agent.sim.world import extract_features, points_in_polygon, rasterise_segments


def test_rasterise_marks_the_cells_a_wall_crosses():
    grid = rasterise_segments(np.array([[0.05, 0.55, 0.95, 0.55]]), 1.0, 1.0, 0.1)
    assert grid.shape == (10, 10)
    assert grid[5].tolist() == [255] * 10
    assert grid.sum() == 255 * 10


def test_points_in_polygon_even_odd():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    pts = np.array([[1, 1], [3, 1], [-0.1, 0.5], [1.9, 1.9]])
    assert points_in_polygon(pts, square).tolist() == [True, False, False, True]


def test_builder_door_gap_and_terrain():
    b = WorldBuilder(10.0, 6.0)
    b.wall(1.0, 3.0, 9.0, 3.0, gaps=[(4.0, 0.9)])
    b.ramp(2.0, 0.5, 6.0, 2.5, 0.4, axis=0)
    b.rect(1.0, 3.5, 4.0, 5.5, indoor=True)
    b.magnetic(8.0, 1.0, 2.0, 30.0)
    w = b.build()
    assert len(w.segments) == 2 + 4
    gap = w.segments[0, 2], w.segments[1, 0]
    assert gap[1] - gap[0] == pytest.approx(0.9)
    assert w.elevation_at(np.array([[4.0, 1.5]]))[0] == pytest.approx(0.2, abs=0.02)
    assert w.vertical_at(np.array([[4.0, 1.5]]))[0] > 0.1
    assert w.vertical_at(np.array([[8.0, 5.0]]))[0] == 0
    assert w.is_indoor(np.array([[2.0, 4.0], [6.0, 4.0]])).tolist() == [True, False]
    assert np.degrees(w.compass_deflection(np.array([[8.0, 1.0], [8.0, 4.0]]))).tolist() == \
        pytest.approx([30.0, 0.0])


def test_features_are_distinct_wall_ends():
    segs = np.array([[0, 0, 5, 0], [5, 0, 5, 5], [0.1, 0.05, 0, 3]], float)
    f = extract_features(segs, merge=0.3, spacing=2.0)
    d = np.hypot(*(f[:, None, :] - f[None, :, :]).transpose(2, 0, 1))
    assert len(f) >= 3
    assert (d[np.triu_indices(len(f), 1)] > 0.3).all()


def test_roadmap_shortest_path_and_errors():
    r = Roadmap()
    for name, x, y in [("a", 0, 0), ("b", 10, 0), ("c", 10, 10), ("d", 0, 10)]:
        r.node(name, x, y)
    r.edge("a", "b", "c", "d", "a")
    np.testing.assert_allclose(r.path(["a", "c"])[[0, -1]], [[0, 0], [10, 10]])
    assert len(r.path(["a", "c"])) == 3
    with pytest.raises(ValueError, match="unknown"):
        r.path(["a", "zz"])
    with pytest.raises(ValueError, match="twice"):
        r.node("a", 1, 1)


def test_trajectory_turns_on_the_spot_and_interpolates():
    opts = DriveOptions(speed=1.0, turn_rate=1.0, pause=0.0, table_rate=50.0)
    t = Trajectory.drive(np.array([[0, 0], [4, 0], [4, 3]], float), 0.0, opts)
    assert t.end_time == pytest.approx(4 + np.pi / 2 + 3, abs=0.05)
    np.testing.assert_allclose(t.pose_at(2.0), [2, 0, 0], atol=1e-9)
    mid_turn = t.pose_at(4.0 + np.pi / 4)
    np.testing.assert_allclose(mid_turn, [4, 0, np.pi / 4], atol=1e-6)
    np.testing.assert_allclose(t.pose_at(100.0), [4, 3, np.pi / 2], atol=1e-9)
    speed, yaw = t.velocity_at(np.array([1.0, 4.5, 100.0]))
    assert speed.tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    assert yaw.tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)


def _min_clearance(scenario) -> float:
    world = scenario.world
    index = SegmentIndex(world.segments, world.width, world.height, reach=1.0, cell=5.0)
    worst = np.inf
    for traj in scenario.trajectories.values():
        xy = traj.poses[::2, :2]
        owner, seg = index.candidates(xy)
        d = point_segment_distance(xy[owner], world.segments[seg])
        per = np.full(len(xy), np.inf)
        np.minimum.at(per, owner, d)
        worst = min(worst, float(per.min()))
    return worst


@pytest.mark.parametrize("name", ["small", "orsc"])
def test_routes_are_collision_free_for_a_50cm_robot(name):
    sc = load_scenario(name)
    assert _min_clearance(sc) >= 0.3      # half the 50 cm width plus 5 cm
    xy = np.concatenate([t.poses[:, :2] for t in sc.trajectories.values()])
    assert (xy > 0).all() and (xy[:, 0] < sc.world.width).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["phase2", "urban500"])
def test_big_scenarios_are_collision_free(name):
    sc = load_scenario(name)
    assert _min_clearance(sc) >= 0.3
    assert len(sc.robots) >= 7


def test_scenario_sizes_and_fleets():
    sc = load_scenario("small")
    assert (sc.world.width, sc.world.height) == (40.0, 30.0)
    assert sc.world.occupancy.shape == (300, 400)
    assert len(sc.robots) == 3
    assert 120 <= sc.duration <= 200
    assert sc.world.indoor_mask.any() and not sc.world.indoor_mask.all()
    orsc = load_scenario("orsc")
    assert len(orsc.robots) == 5
    assert set(SCENARIOS) == {"small", "orsc", "phase2", "phase2long", "urban500"}
    with pytest.raises(ValueError, match="unknown scenario"):
        load_scenario("mars")


def test_small_routes_overlap_so_maps_can_join():
    sc = load_scenario("small")
    names = sc.robot_names
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pa, pb = sc.trajectories[a].poses[::10, :2], sc.trajectories[b].poses[::10, :2]
            d = np.hypot(*(pa[:, None, :] - pb[None, :, :]).transpose(2, 0, 1))
            assert (d < 1.0).sum() > 10, f"{a} and {b} never share ground"


def test_world_is_deterministic_in_the_seed():
    a, b, c = load_scenario("orsc", seed=1), load_scenario("orsc", seed=1), load_scenario("orsc",
                                                                                          seed=2)
    np.testing.assert_array_equal(a.world.segments, b.world.segments)
    assert a.world.segments.shape != c.world.segments.shape or \
        not np.array_equal(a.world.segments, c.world.segments)


@pytest.mark.parametrize("name", ["small", "orsc"])
def test_movers_stay_clear_of_walls_and_only_cross_robot_lanes(name):
    sc = load_scenario(name)
    world = sc.world
    index = SegmentIndex(world.segments, world.width, world.height, reach=1.0, cell=5.0)
    t = np.arange(0.0, sc.duration, 0.2)
    for m in sc.movers:
        xy, _ = m.positions_at(t)
        owner, seg = index.candidates(xy)
        d = point_segment_distance(xy[owner], world.segments[seg])
        assert d.min() >= m.width / 2, f"{m.name} walks through a wall"
        for robot, traj in sc.trajectories.items():
            gap = np.hypot(*(traj.pose_at(t)[:, :2] - xy).T)
            # Boxes may touch only while one crosses the other's lane: a few seconds at most.
            touching_s = 0.2 * np.sum(gap < m.width / 2 + 0.3)
            assert touching_s <= 4.0, f"{m.name} and {robot} overlap for {touching_s:.1f} s"


def test_small_robots_never_meet():
    sc = load_scenario("small")
    t = np.arange(0.0, sc.duration, 0.1)
    pos = {n: tr.pose_at(t)[:, :2] for n, tr in sc.trajectories.items()}
    names = sorted(pos)
    gaps = [np.hypot(*(pos[a] - pos[b]).T).min() for i, a in enumerate(names)
            for b in names[i + 1:]]
    assert min(gaps) > 1.0
