"""Scenario 1 (real network fault): a robot's link is down for 2 minutes of robot time while it
keeps mapping; after it comes back every agent holds the same submaps, constraints and master
lockdowns, its poses agree with the master's, and nothing is lost.

GCS + 2 robots of the ``small`` scenario (r1 maps for 15 s, r2 for 40 s), each in its own
network namespace on a bridge; the dropout is ``ip link set <port> down`` on the bridge, not a
fault rule in the transport.
"""

from __future__ import annotations

import pytest

from tests.support.netns_support import require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

DOWN_AT, DOWN_S = 15.0, 120.0
# r2's readings last 40 s of robot time: it maps through the first part of the outage on an idle
# machine and through most of it on a loaded one, where the front-end, not the clock, sets the
# pace (measured ~2 robot s per wall s with 8 engineers on 2 cores)
DURATION, SCALE = 40.0, 8.0
# Long enough for one lost fetch reply: resync waits ``fetch_timeout_s`` (30 s) of *wall* time
# for a batch whatever the clock's scale, 240 robot s here. (A run on a loaded machine lacked
# r1's last submap on r2 when the window was 240 robot s.)
SETTLE_S = 600.0


def test_robot_link_down_two_minutes_then_everyone_converges(tmp_path):
    require_netns()
    from deploy.netns import analysis
    from deploy.netns.fleet import FleetOptions, NetnsFleet

    # r1 maps only briefly (CPU is scarce on CI); it still relays, stores and optimises
    opts = FleetOptions(robots=["r1", "r2"], duration_s=DURATION, scale=SCALE,
                        robot_durations={"r1": 15.0}, budget_bps=40_000.0,
                        cycle={"matcher": False})
    with NetnsFleet(opts, tmp_path) as f:
        t_down = max(DOWN_AT, f.wait_ready())
        f.wait_until(t_down)
        out = f.cut_off("r2", t_down + DOWN_S, wall_limit_s=60)
        down_wall, up_wall, t_up = out.down_wall, out.up_wall, out.up_clock
        converged = f.wait_converged(settle_s=SETTLE_S, wall_limit_s=SETTLE_S / SCALE + 15)
        codes = f.stop()
        summaries = f.summaries()
        stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    assert all(c == 0 for c in codes.values()), codes
    missing = analysis.missing_items(stores)
    assert not any(missing.values()), {a: m[:5] for a, m in missing.items()}
    made_while_down = analysis.produced_between(stores["r2"], "r2", down_wall, up_wall)
    assert made_while_down >= 1, "r2 did not keep mapping while cut off"
    grids = {a: analysis.closed_grids(h) for a, h in stores.items()}
    assert len({frozenset(g) for g in grids.values()}) == 1  # same closed submaps everywhere
    dt, dr = analysis.disagreement(summaries, f.master)
    assert dt <= 0.05, f"pose disagreement with master {dt:.3f} m"
    # r2 kept optimising its own graph while cut off
    assert analysis.cycles_between(summaries["r2"], t_down + 10, t_up - 10)
    catch = analysis.catch_up_after(stores, up_wall, SCALE)
    assert catch["after_s"] is not None
    print(f"\nscenario 1: r2 down {DOWN_S:.0f} s robot time, made {made_while_down} submaps "
          f"meanwhile; every agent held every earlier submap {catch['after_s']:.1f} s after "
          f"link up, same items everywhere at +{converged - t_up:.1f} s; "
          f"{len(grids['gcs'])} closed submaps; disagreement {dt * 100:.2f} cm")
