"""Scenario 3: a robot agent SIGKILLed mid-run (in its own namespace) and restarted from its
store: no submap or constraint lost, envelope and submap sequence numbers continue, no
duplicates anywhere in the fleet."""

from __future__ import annotations

import time

import pytest

from tests.support.netns_support import require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

# r1's readings run long enough that it still has some left after a restart on a busy machine
# (a restarted robot skips the readings it missed while down, as a real one would)
SCALE = 4.0


def test_sigkilled_robot_restarts_from_its_store(tmp_path):
    require_netns()
    from deploy.netns import analysis
    from deploy.netns.fleet import FleetOptions, NetnsFleet
    from protocol import envelope

    opts = FleetOptions(robots=["r1", "r2"], duration_s=100.0, robot_durations={"r2": 10.0},
                        scale=SCALE, budget_bps=40_000.0, cycle={"matcher": False})
    with NetnsFleet(opts, tmp_path) as f:
        t0 = f.wait_ready()
        f.wait_until(t0 + 8.0)
        f.kill("r1")
        kill_wall = time.time()
        time.sleep(1.0)
        f.restart("r1")
        converged = f.wait_converged(settle_s=200.0, wall_limit_s=70)
        codes = f.stop()
        stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    assert all(c == 0 for c in codes.values()), codes
    missing = analysis.missing_items(stores)
    assert not any(missing.values()), {a: m[:5] for a, m in missing.items()}
    assert analysis.sequence_reuse(stores) == []
    own = stores["r1"]
    before = {k: h for k, h in own.items() if h.stored_at < kill_wall}
    after = {k: h for k, h in own.items() if h.stored_at > kill_wall + 1.0}
    env_seq = {k: envelope.decode(h.payload, key_expr=k) for k, h in own.items()}
    mine = [e for e in env_seq.values() if e.sender == "r1"]
    old = [env_seq[k].seq for k in before if env_seq[k].sender == "r1"]
    new = [env_seq[k].seq for k in after if env_seq[k].sender == "r1"]
    assert old and new and min(new) > max(old), "envelope numbers did not continue"
    grids_before = {sid for sid, t in analysis.closed_grids(own).items()
                    if sid[0] == "r1" and t < kill_wall}
    grids_after = {sid for sid, t in analysis.closed_grids(own).items()
                   if sid[0] == "r1" and t > kill_wall + 1.0}
    assert grids_before and grids_after
    assert min(s for _, s in grids_after) > max(s for _, s in grids_before)
    # every agent holds everything r1 acknowledged (stored) before it died
    for a, held in stores.items():
        assert set(before) <= set(held), a
    print(f"\nscenario 3: r1 SIGKILLed with {len(grids_before)} closed submaps and "
          f"{len(old)} envelopes; after restart {len(grids_after)} more submaps "
          f"(seq {min(s for _, s in grids_after)}..), envelope seq {max(old)} -> {min(new)}; "
          f"{len(mine)} r1 envelopes in its store, no reuse")
