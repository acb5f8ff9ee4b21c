"""The corrected keyframe logs' reader, the beam geometry and the seeded odometry noise."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from agent.geometry import compose, relative, wrap_angle
from agent.io.beams import exact_angle, flaser_geometry
from agent.io.corrected import corrected_readings, no_return_range, read_corrected
from agent.io.odometry_noise import LEVELS, chain, motion_parts, noise_level, noisy_odometry
from agent.sensors import LaserScan, Odometry
from tests.support.datasets import corrected_path

CORRECTED = ["acapulco", "aces", "belgioioso", "edmonton", "fhw", "freiburg-101",
             "freiburg-campus", "infinite-corridor", "intel", "orebro", "seattle"]


def test_beam_geometry_by_count() -> None:
    for n in (180, 360):
        a0, inc = flaser_geometry(n)
        assert a0 == pytest.approx(-np.pi / 2) and inc == pytest.approx(np.pi / n)
        assert a0 + (n - 1) * inc < np.pi / 2          # one step short of +90 deg
    for n in (181, 361):
        a0, inc = flaser_geometry(n)
        assert a0 + (n - 1) * inc == pytest.approx(np.pi / 2)  # both ends
    with pytest.raises(ValueError):
        flaser_geometry(1)


def test_float32_scan_angles_restored_to_their_geometry() -> None:
    """sensor_msgs/LaserScan holds float32 angles: the float64 geometry they rounded comes
    back exactly; any other value is left as it is, and nothing moves by a float32 step."""
    f32 = lambda v: float(np.float32(v))  # noqa: E731
    for n in (180, 181, 360, 361):
        for v in flaser_geometry(n):
            assert f32(v) != v and exact_angle(f32(v)) == v
    for v in (np.radians(0.25), np.pi / 512, -3 * np.pi / 4, np.radians(135)):
        assert exact_angle(f32(v)) == v
    rng = np.random.default_rng(0)
    for v in rng.uniform(-np.pi, np.pi, 200):
        got = exact_angle(f32(v))
        assert f32(got) == f32(v)                       # never beyond the float32 rounding
    assert exact_angle(0.0123456) == 0.0123456          # a float64 value is no float32 rounding
    assert exact_angle(0.0) == 0.0 and np.isnan(exact_angle(float("nan")))
    assert exact_angle(1e30) == 1e30


def test_no_return_value_from_the_readings() -> None:
    r = np.full((10, 100), 5.0, np.float32)
    r[:, :5] = 81.91
    assert no_return_range(r) == pytest.approx(81.91)   # repeated maximum: "nothing seen"
    r[:, :5] = 5.0
    r[0, 0] = 30.0
    assert no_return_range(r) > 30.0                     # a single far echo stays a reading


@pytest.mark.parametrize("name,beams,clock", [("intel", 180, "nominal"),
                                              ("acapulco", 181, "logged"),
                                              ("freiburg-101", 360, "logged"),
                                              ("belgioioso", 361, "nominal")])
def test_reads_every_shape_of_file(datasets, name, beams, clock) -> None:
    log = read_corrected(corrected_path(datasets, name))
    assert log.beams == beams
    assert log.clock == clock
    assert (np.diff(log.stamps) > 0).all()
    assert log.poses.shape == (len(log.stamps), 3) and len(log.stamps) > 200
    readings = corrected_readings(log, np.zeros((len(log.stamps), 3)))
    assert isinstance(readings[0], Odometry) and isinstance(readings[1], LaserScan)
    assert readings[1].stamp == readings[0].stamp
    assert readings[1].angle_min + (beams - 1) * readings[1].angle_increment <= np.pi / 2 + 1e-9


def test_every_corrected_log_reads(datasets) -> None:
    for name in CORRECTED:
        log = read_corrected(corrected_path(datasets, name))
        assert log.beams in (180, 181, 360, 361), name
        assert 0 < log.range_max < 100, name


def test_malformed_line_named(tmp_path) -> None:
    good = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.0 pippo 1.0\n"
    path = tmp_path / "x.log.gz"
    with gzip.open(path, "wt") as f:
        f.write(good + "FLASER 3 1.0 oops 3.0 0 0 0 0 0 0 2.0 pippo 2.0\n")
    with pytest.raises(ValueError, match=r"x.log.gz:2: .*not a number"):
        read_corrected(path)
    with gzip.open(path, "wt") as f:
        f.write(good + "FLASER 4 1.0 2.0 3.0 4.0 0 0 0 0 0 0 2.0 pippo 2.0\n")
    with pytest.raises(ValueError, match=r":2: FLASER with 4 readings after scans of 3"):
        read_corrected(path)
    with gzip.open(path, "wt") as f:
        f.write("BOGUS 1 2 3\n")
    with pytest.raises(ValueError, match=r":1: unknown message type"):
        read_corrected(path)


def _poses(n=400, seed=3):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.uniform(0.3, 1.0, n), rng.normal(0, 0.05, n),
                             rng.normal(0, 0.3, n)])
    steps[::7, 0] *= -0.3                                # some backward steps
    out = [np.zeros(3)]
    for s in steps:
        out.append(compose(out[-1], s))
    return np.array(out)


def test_chain_inverts_motion_parts() -> None:
    p = _poses()
    back = compose(p[0], chain(motion_parts(p)))
    assert np.abs(back[:, :2] - p[:, :2]).max() < 1e-9
    assert np.abs(wrap_angle(back[:, 2] - p[:, 2])).max() < 1e-9


def test_noise_reproducible_per_seed_and_levels_differ() -> None:
    p = _poses()
    a = noisy_odometry(p, "moderate", 7)
    assert np.array_equal(a, noisy_odometry(p, "moderate", 7))
    assert not np.allclose(a, noisy_odometry(p, "moderate", 8))
    true = relative(p[:-1], p[1:])
    err = {}
    for level in LEVELS:
        o = noisy_odometry(p, level, 7)
        e = relative(true, relative(o[:-1], o[1:]))
        err[level] = (np.median(np.hypot(e[:, 0], e[:, 1])), np.median(np.abs(e[:, 2])))
    assert err["hard"][0] > 1.5 * err["moderate"][0]
    assert err["hard"][1] > 1.5 * err["moderate"][1]
    with pytest.raises(ValueError, match="unknown odometry noise level"):
        noise_level("extreme")


def test_noise_proportional_to_motion() -> None:
    p = np.zeros((50, 3))                                # standing still: no noise at all
    assert np.allclose(noisy_odometry(p, "hard", 1), 0.0)
    p = _poses()
    o = noisy_odometry(p, "moderate", 2)
    parts_true, parts_noisy = motion_parts(p), motion_parts(o)
    d = np.abs(parts_noisy[:, 1] - parts_true[:, 1])
    # the translational error scales with the step: 5 % of it (plus 1 cm per rad turned)
    turn = np.abs(wrap_angle(parts_true[:, 0] + parts_true[:, 2]))
    ratio = d / (0.05 * np.abs(parts_true[:, 1]) + 0.01 * turn)
    assert 0.6 < np.median(ratio) < 0.8                  # median |N(0, 1)| = 0.674


def test_turn_on_the_spot_errs_by_its_turn_not_its_chord() -> None:
    # a pose point 0.2 m ahead of the axle turning 30 deg on the spot moves 10 cm nearly
    # sideways (|rot1| 75 deg, towards the reverse): the heading error is 5 % of the 30 deg
    # turn, as the wheels'
    rng = np.random.default_rng(4)
    out, pose = [np.zeros(3)], np.zeros(3)
    lever = np.array([0.2, 0.0, 0.0])
    for sign in rng.choice([-1.0, 1.0], 400):
        axle = compose(pose, -lever)
        pose = compose(compose(axle, np.array([0.0, 0.0, sign * np.radians(30)])), lever)
        out.append(pose)
    p = np.array(out)
    assert np.median(np.abs(np.degrees(motion_parts(p)[:, 0]))) > 60
    o = noisy_odometry(p, "moderate", 3)
    e = np.degrees(wrap_angle(relative(o[:-1], o[1:])[:, 2] - relative(p[:-1], p[1:])[:, 2]))
    # sigma = 0.05 * 30 deg + 0.5 deg/m * 0.1 m = 1.55 deg; median |.| = 0.674 sigma
    assert 0.8 < np.median(np.abs(e)) < 1.3


def test_hard_has_a_slow_heading_bias() -> None:
    # a straight line, 1 m per step: moderate's heading error is a zero-mean walk, hard's
    # drifts by about 0.3 deg per metre one way
    n = 300
    p = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
    drift = {}
    for level in LEVELS:
        ends = [np.degrees(noisy_odometry(p, level, s)[-1, 2]) for s in range(20)]
        drift[level] = np.median(np.abs(ends))
    # moderate: sqrt(299) * 0.5 deg ~ 9 deg (median |.| ~ 6); hard: 0.3 deg/m * 299 m
    assert drift["moderate"] < 20
    assert drift["hard"] > 60


def test_corrected_keyframes_found_on_the_raw_clock(datasets) -> None:
    from agent.io.carmen import read_carmen_arrays
    from agent.io.corrected import clock_offset

    raw = np.sort(read_carmen_arrays(datasets / "carmen" / "aces.clf.gz")["scan_stamps"])
    log = read_corrected(corrected_path(datasets, "aces"))
    offset, idx = clock_offset(raw, log.logged)
    assert offset == pytest.approx(70.1797, abs=1e-3)    # the raw log's first message
    assert (idx >= 0).all()
    assert np.abs(raw[idx] - (log.logged + offset)).max() < 2e-3
