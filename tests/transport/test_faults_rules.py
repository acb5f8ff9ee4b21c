"""Fault rules on their own: parsing, errors that name the field, windows, partitions, seeded
drop statistics, bandwidth caps, and the example files in deploy/faults/."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from agent.transport.faults import FaultConfigError, FaultPlan, load_fault_plan, parse_fault_plan

ROOT = Path(__file__).resolve().parents[2]


def test_link_down_window_is_half_open_and_both_ways():
    plan = parse_fault_plan({"link_down": [{"agent": "r2", "start_s": 10, "end_s": 20}]})
    assert plan.reachable("r1", "r2", 9.999)
    assert not plan.reachable("r1", "r2", 10.0) and not plan.reachable("r2", "r1", 15.0)
    assert not plan.reachable("r2", "gcs", 19.999)
    assert plan.reachable("r1", "r2", 20.0)
    assert plan.reachable("r1", "r3", 15.0)  # others unaffected
    assert plan.cut_off("r2", 15.0) and not plan.cut_off("r1", 15.0)


def test_partition_separates_groups_only():
    plan = parse_fault_plan(
        {"partition": [{"groups": [["r1", "r2"], ["r3", "gcs"]], "start_s": 5, "end_s": 8}]}
    )
    assert not plan.reachable("r1", "r3", 6) and not plan.reachable("gcs", "r2", 6)
    assert plan.reachable("r1", "r2", 6) and plan.reachable("r3", "gcs", 6)
    assert plan.reachable("r1", "r4", 6)  # in no group
    assert plan.reachable("r1", "r3", 8)


def test_drop_fraction_is_seeded_and_statistically_right():
    plan = parse_fault_plan({"seed": 7, "drop": [{"fraction": 0.25}]})
    ids = [f"k/{i}#{i}" for i in range(4000)]
    dropped = [plan.dropped("a", "b", m, 1.0) for m in ids]
    n = sum(dropped)
    # Binomial(4000, 0.25): sd ~ 27; 5 sd either side.
    assert abs(n - 1000) < 140
    # Same seed, same decisions (a rerun loses the same messages); other seed, others.
    assert dropped == [plan.dropped("a", "b", m, 1.0) for m in ids]
    other = parse_fault_plan({"seed": 8, "drop": [{"fraction": 0.25}]})
    assert dropped != [other.dropped("a", "b", m, 1.0) for m in ids]
    # Each link has its own coin.
    assert dropped != [plan.dropped("a", "c", m, 1.0) for m in ids]


def test_drop_rules_compose_and_respect_agents_and_windows():
    plan = parse_fault_plan({"drop": [
        {"fraction": 0.5},
        {"fraction": 0.5, "agents": ["r3"], "start_s": 10, "end_s": 20},
    ]})
    ids = [f"m{i}" for i in range(4000)]
    lost_r3 = sum(plan.dropped("r1", "r3", m, 15) for m in ids) / len(ids)
    lost_r2 = sum(plan.dropped("r1", "r2", m, 15) for m in ids) / len(ids)
    lost_r3_later = sum(plan.dropped("r1", "r3", m, 25) for m in ids) / len(ids)
    assert abs(lost_r3 - 0.75) < 0.04  # 1 - 0.5 * 0.5
    assert abs(lost_r2 - 0.5) < 0.04
    assert abs(lost_r3_later - 0.5) < 0.04
    assert not parse_fault_plan({"drop": [{"fraction": 0.0}]}).dropped("a", "b", "x", 0)
    assert parse_fault_plan({"drop": [{"fraction": 1.0}]}).dropped("a", "b", "x", 0)


def test_bandwidth_cap_tightest_active_wins():
    plan = parse_fault_plan({"bandwidth_cap": [
        {"bps": 4000, "agent": "r1", "start_s": 10, "end_s": 20},
        {"bps": 6000},
    ]})
    assert plan.bandwidth_cap_bps("r1", 15) == 4000
    assert plan.bandwidth_cap_bps("r1", 25) == 6000
    assert plan.bandwidth_cap_bps("r2", 15) == 6000
    assert FaultPlan().bandwidth_cap_bps("r1", 0) is None
    assert FaultPlan().empty and not plan.empty


@pytest.mark.parametrize(
    ("data", "where", "why"),
    [
        ({"link_down": [{"agent": "r2", "start_s": 10, "end_s": 5}]}, "link_down[0]",
         "must be after start_s"),
        ({"link_down": [{"start_s": 1, "end_s": 5}]}, "link_down[0].agent", "required"),
        ({"drop": [{"fraction": 1.5}]}, "drop[0].fraction", "less than or equal to 1"),
        ({"bandwidth_cap": [{"bps": 0}]}, "bandwidth_cap[0].bps", "greater than 0"),
        ({"partition": [{"groups": [["a", "b"], ["b"]]}]}, "partition[0].groups",
         "'b' is in group [0] and group [1]"),
        ({"partition": [{"groups": [["a"]]}]}, "partition[0].groups", "at least 2"),
        ({"link_dwn": []}, "link_dwn", "unknown field"),
        ({"drop": [{"fraction": 0.1, "agent": "r1"}]}, "drop[0].agent", "unknown field"),
    ],
)
def test_bad_values_name_the_field_and_why(data, where, why):
    with pytest.raises(FaultConfigError) as err:
        parse_fault_plan(data, "f.toml")
    msg = str(err.value)
    assert msg.startswith(f"f.toml: {where}:"), msg
    assert why in msg


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(FaultConfigError, match="cannot read"):
        load_fault_plan(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[link_down]\nagent = ")
    with pytest.raises(FaultConfigError, match="not valid TOML"):
        load_fault_plan(bad)


def test_example_files_load_and_dropout_is_a_minute_mid_run():
    files = sorted((ROOT / "deploy" / "faults").glob("*.toml"))
    assert len(files) >= 4
    for f in files:
        assert not load_fault_plan(f).empty, f
    dropout = load_fault_plan(ROOT / "deploy" / "faults" / "dropout.toml")
    (rule,) = dropout.link_down
    assert math.isclose(rule.end_s - rule.start_s, 60.0)
    assert rule.start_s > 0 and rule.end_s < 142  # inside the small demo's robot time
