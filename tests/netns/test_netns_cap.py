"""Scenario 4, CI size: the fleet (GCS + the small scenario's 3 robots) through one shared
500 kbit/s (robot time) bottleneck: everything still reaches everyone; goodput per class and the
time until a closed submap reaches every agent (median, p95) are measured. The 7-robot phase2
fleet runs in ``magicmap bench faults``."""

from __future__ import annotations

import pytest

from tests.support.netns_support import require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

CAP_KBIT, SCALE, DURATION = 500.0, 6.0, 25.0


def test_fleet_through_a_shared_500_kbit_link(tmp_path):
    require_netns()
    from deploy.netns import analysis
    from deploy.netns.fleet import FleetOptions, NetnsFleet

    opts = FleetOptions(duration_s=DURATION, scale=SCALE, budget_bps=40_000.0,
                        cap_kbit=CAP_KBIT, cycle={"matcher": False})
    with NetnsFleet(opts, tmp_path) as f:
        f.wait_ready()
        converged = f.wait_converged(settle_s=200.0, wall_limit_s=70)
        seconds = f.now()
        cap = f.lab.shared_cap_stats()
        codes = f.stop()
        summaries = f.summaries()
        stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    assert all(c == 0 for c in codes.values()), codes
    assert not any(analysis.missing_items(stores).values())
    lat = analysis.percentiles(analysis.spread_latencies(stores, SCALE))
    assert lat["n"] >= 3 and lat["median"] is not None
    goodput = analysis.traffic(summaries, seconds)
    total = sum(sum(c.values()) for c in goodput.values())
    link_kbit = 8.0 * cap["bytes"] / 1000.0 / seconds  # frames through the cap per robot s
    assert total <= link_kbit * 1.05 + 1.0  # what agents sent fits in what crossed the link
    assert link_kbit <= CAP_KBIT * 1.1
    print(f"\nscenario 4 (CI): {len(f.robots)} robots, cap {CAP_KBIT:.0f} kbit/s: link carried "
          f"{link_kbit:.1f} kbit/s (drops {cap['drops']}), goodput {total:.1f} kbit/s; closed "
          f"submap reached all agents after median {lat['median']:.1f} s, p95 {lat['p95']:.1f} s"
          f" (n={lat['n']})")
