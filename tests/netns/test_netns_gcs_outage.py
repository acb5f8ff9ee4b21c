"""Scenario 2 (real network fault): the GCS (master) is cut off; the robots keep mapping,
exchanging and optimising among themselves, and re-lock to the master when it returns: every
closed submap ends with a master lockdown, every agent's poses agree with the master's."""

from __future__ import annotations

import pytest

from tests.support.netns_support import require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

DOWN_S, SCALE = 90.0, 8.0  # 11 s of wall time: longer than Zenoh's 10 s lease


def test_gcs_down_robots_carry_on_then_relock(tmp_path):
    require_netns()
    from deploy.netns import analysis
    from deploy.netns.fleet import FleetOptions, NetnsFleet

    opts = FleetOptions(robots=["r1", "r2"], duration_s=50.0, scale=SCALE, budget_bps=40_000.0,
                        cycle={"matcher": False})
    with NetnsFleet(opts, tmp_path) as f:
        t_down = f.wait_ready()
        out = f.cut_off("gcs", t_down + DOWN_S, wall_limit_s=60)
        down_wall, up_wall, t_up = out.down_wall, out.up_wall, out.up_clock
        converged = f.wait_converged(settle_s=600.0, wall_limit_s=90)  # see test_netns_dropout
        codes = f.stop()
        summaries = f.summaries()
        stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    assert all(c == 0 for c in codes.values()), codes
    missing = analysis.missing_items(stores)
    assert not any(missing.values()), {a: m[:5] for a, m in missing.items()}
    # while the GCS was away the robots mapped, and each stored the other's new submaps
    for r, other in (("r1", "r2"), ("r2", "r1")):
        made = {sid for sid, t in analysis.closed_grids(stores[other]).items()
                if sid[0] == other and down_wall <= t < up_wall}
        got = {sid for sid, t in analysis.closed_grids(stores[r]).items()
               if sid in made and t < up_wall + 1.0}
        assert made and got == made, (r, other, made, got)
        assert analysis.cycles_between(summaries[r], t_down + 5, t_up - 5), r
    # re-locked: the master locked every closed submap, and everyone agrees with it
    closed, locked = analysis.lockdown_coverage(stores["gcs"])
    assert closed > 0 and locked == closed, (closed, locked)
    dt, dr = analysis.disagreement(summaries, f.master)
    assert dt <= 0.05, f"pose disagreement with master {dt:.3f} m"
    catch = analysis.catch_up_after(stores, up_wall, SCALE)
    print(f"\nscenario 2: gcs down {DOWN_S:.0f} s robot time; robots exchanged "
          f"{len(made)}+ submaps meanwhile; gcs held every earlier submap "
          f"{catch['after_s']:.1f} s after link up; {locked}/{closed} closed submaps locked; "
          f"disagreement {dt * 100:.2f} cm")
