"""The demo report's accuracy figures and the demo's end-state reading, on small known inputs."""

from __future__ import annotations

import numpy as np
import pytest

from agent.config import ConfigError, parse_config
from agent.eval.fleet import ate_split, gps_average_baseline, holdings_converged
from agent.sensors import GpsFix
from agent.transport import TransportOptions
from protocol.digest import Digest


class StraightTruth:
    """Robots driving east at 1 m/s from (0, 0) and (0, 10)."""

    start = {"r1": (0.0, 0.0), "r2": (0.0, 10.0)}

    def pose(self, robot, stamps):
        t = np.atleast_1d(np.asarray(stamps, dtype=np.float64))
        x0, y0 = self.start[robot]
        return np.stack([x0 + t, np.full_like(t, y0), np.zeros_like(t)], axis=-1)


def test_the_ate_split_finds_a_common_offset_and_a_rotation() -> None:
    truth = StraightTruth()
    t = np.arange(0.0, 30.0, 1.0)
    shifted = {r: np.column_stack([t, truth.pose(r, t) + [1.0, -2.0, 0.0]]) for r in truth.start}
    sp = ate_split(shifted, truth)
    assert sp["offset_m"] == pytest.approx(np.hypot(1.0, 2.0))
    assert sp["after_offset_m"] == pytest.approx(0.0, abs=1e-9)
    assert sp["rotation_deg"] == pytest.approx(0.0, abs=1e-9)
    # the whole estimate rotated by 2 degrees about the origin: removing the offset leaves
    # most of it, and the rigid fit finds the rotation
    a = np.radians(2.0)
    rot = {}
    for r in truth.start:
        p = truth.pose(r, t)
        x = np.cos(a) * p[:, 0] - np.sin(a) * p[:, 1]
        y = np.sin(a) * p[:, 0] + np.cos(a) * p[:, 1]
        rot[r] = np.column_stack([t, x, y, p[:, 2] + a])
    sp = ate_split(rot, truth)
    assert sp["rotation_deg"] == pytest.approx(-2.0, abs=1e-6)  # the fit undoes it
    assert sp["heading_error_deg"] == pytest.approx(2.0, abs=1e-6)
    assert sp["after_offset_m"] > 0.1


def test_the_gps_average_baseline_is_the_mean_error_of_the_usable_fixes() -> None:
    truth = StraightTruth()
    datum = (500_000.0, 4_000_000.0)

    def fix(robot, t, ex, ey, hdop=0.9, sats=10):
        p = truth.pose(robot, t)[0]
        return GpsFix(stamp=t, easting=datum[0] + p[0] + ex, northing=datum[1] + p[1] + ey,
                      hdop=hdop, satellites=sats, fix=True)

    fixes = {"r1": [fix("r1", 1.0, 2.0, 0.0), fix("r1", 2.0, 4.0, 0.0),
                    fix("r1", 3.0, 50.0, 50.0, hdop=3.0)],  # fails the HDOP threshold
             "r2": [fix("r2", 1.0, 0.0, 3.0), fix("r2", 2.0, 0.0, 3.0, sats=5)]}  # 5 sats: out
    b = gps_average_baseline(fixes, truth, datum)
    assert b["mean_error"] == pytest.approx([2.0, 1.0])
    assert b["ate_m"] == pytest.approx(np.hypot(2.0, 1.0))
    assert b["robots"]["r1"]["fixes"] == 2 and b["robots"]["r2"]["fixes"] == 1


def digest(entries: dict[str, int]) -> Digest:
    prefix = "magicmap/f/robots/r1/submaps/"
    return Digest.of("x", 0.0, {f"{prefix}{k}/grid": v for k, v in entries.items()})


def test_holdings_converge_when_each_agent_holds_what_the_master_held_before_and_after() -> None:
    m1 = digest({"1": 1, "2": 2})
    m2 = digest({"1": 1, "2": 3, "3": 0})  # the master kept working meanwhile
    assert holdings_converged(m1, [digest({"1": 1, "2": 2}), digest({"1": 1, "2": 3})], m2)
    assert not holdings_converged(m1, [digest({"1": 1})], m2)  # lacks 2
    assert not holdings_converged(m1, [digest({"1": 1, "2": 2, "9": 0})], m2)  # the master lacks 9
    assert not holdings_converged(m1, [None], m2)


def test_the_zenoh_lease_is_configurable_and_checked() -> None:
    conf = TransportOptions(lease_s=2.0).zenoh_config()
    assert conf.get_json("transport/link/tx/lease") == "2000"
    gcs = {"id": "gcs", "role": "gcs"}
    cfg = parse_config({"agent": gcs, "zenoh": {"lease_s": 3.5, "rejoin_gap_s": 4}})
    assert cfg.zenoh.lease_s == 3.5 and cfg.zenoh.rejoin_gap_s == 4.0
    with pytest.raises(ConfigError, match="zenoh.lease_s"):
        parse_config({"agent": gcs, "zenoh": {"lease_s": 0.01}})
    with pytest.raises(ConfigError, match="resync.fetch_retries"):
        parse_config({"agent": gcs, "resync": {"fetch_retries": -1}})


def test_the_demo_ate_targets_are_issue_19s() -> None:
    from agent.demo.report import ate_targets

    # GPS only: within 1.1 x what GPS allows, and 2 cm after one rigid fit
    t = ate_targets(1.39, 0.011, 1.43, surveyed_start=False)
    assert t["ate_max_m"] == pytest.approx(1.573) and t["aligned_max_m"] == 0.02
    assert t["ate_ok"] and t["aligned_ok"] and t["met"]
    assert not ate_targets(1.60, 0.011, 1.43, surveyed_start=False)["met"]
    assert not ate_targets(1.39, 0.03, 1.43, surveyed_start=False)["met"]
    # surveyed start: 5 cm absolute, whatever GPS allows
    s = ate_targets(0.03, 0.011, 1.43, surveyed_start=True)
    assert s["ate_max_m"] == 0.05 and s["aligned_max_m"] is None and s["met"]
    assert not ate_targets(0.06, 0.011, 1.43, surveyed_start=True)["met"]
    assert ate_targets(None, None, 1.43, surveyed_start=False)["met"] is None
