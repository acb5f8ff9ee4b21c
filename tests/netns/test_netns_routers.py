"""Beyond one LAN: the fleet of ``deploy/routers/`` (robot r1 at site A, r2 at site B, the GCS on
a network of its own), every agent a Zenoh client of its site's router, the three routers
(``magicmap router``) joined by a backbone. Each network is a namespace bridge with its own
/24; no host routes between them, so everything crosses through the routers.

1. Clean run, on a peer mesh (one LAN) and through the routers: the same end state (nothing
   lost, the same items and closed submaps everywhere, poses within 5 cm of the master's),
   and every agent holds every item within 10 s of robot time of the end.
2. Site B's backbone link down 60 s of robot time (past the routers' lease) while r2 maps,
   then up: r2 and its router carry on alone, the routers link again, and once back the same
   end state.
3. Site A's router SIGKILLed while r1 maps, started again: r1's client session reconnects by
   itself, the same end state.
"""

from __future__ import annotations

import time

import pytest

from tests.support.netns_support import require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

SCALE = 4.0
END_TARGET_S = 10.0


def _end_state(f, codes):
    from deploy.netns import analysis

    summaries = f.summaries()
    stores = analysis.read_stores({a: f.store_path(a) for a in f.agents})
    assert all(c == 0 for c in codes.values()), codes
    missing = analysis.missing_items(stores)
    assert not any(missing.values()), {a: m[:5] for a, m in missing.items()}
    grids = {a: analysis.closed_grids(h) for a, h in stores.items()}
    assert len({frozenset(g) for g in grids.values()}) == 1  # same closed submaps everywhere
    assert {r for r, _ in grids["gcs"]} == set(f.robots)  # both sites' robots in every map
    dt, _ = analysis.disagreement(summaries, f.master)
    assert dt <= 0.05, f"pose disagreement with master {dt:.3f} m"
    end = analysis.delivery_after_end(stores, SCALE)
    assert end["after_s"] is not None
    return stores, grids, dt, end


@pytest.mark.parametrize("mesh", ["peer", "routed"])
def test_routed_fleet_reaches_the_peer_mesh_end_state(tmp_path, mesh):
    """The same routes and checks on a peer mesh (one LAN) and through the routers."""
    require_netns()
    from deploy.netns.fleet import FleetOptions, NetnsFleet
    from deploy.netns.routed import RoutedFleet

    opts = FleetOptions(robots=["r1", "r2"], duration_s=30.0, robot_durations={"r1": 20.0},
                        scale=SCALE, budget_bps=40_000.0, cycle={"matcher": False})
    kind = RoutedFleet if mesh == "routed" else NetnsFleet
    with kind(opts, tmp_path) as f:
        f.wait_ready(wall_limit_s=120)
        converged = f.wait_converged(settle_s=120.0, wall_limit_s=90)
        codes = f.stop()
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    _, grids, dt, end = _end_state(f, codes)
    print(f"\n{mesh}, clean: {len(grids['gcs'])} closed submaps, {end['items']} items at every "
          f"agent {end['after_s']:.1f} s (robot) after the end; disagreement {dt * 100:.2f} cm")
    assert end["after_s"] <= END_TARGET_S


def test_routed_fleet_site_link_down_then_back(tmp_path):
    require_netns()
    from deploy.netns import analysis
    from deploy.netns.fleet import FleetOptions
    from deploy.netns.routed import RoutedFleet

    # longer than the routers' 10 s (wall) lease at this clock scale: the link between the
    # sites is closed, and dialled again once it is back
    down_s = 60.0
    opts = FleetOptions(duration_s=90.0, robot_durations={"r1": 20.0}, scale=SCALE,
                        budget_bps=40_000.0, cycle={"matcher": False})
    with RoutedFleet(opts, tmp_path) as f:
        t_down = f.wait_ready(wall_limit_s=120)
        out = f.cut_backbone("router-b", t_down + down_s, wall_limit_s=60)
        converged = f.wait_converged(settle_s=120.0, wall_limit_s=90)
        codes = f.stop()
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    stores, grids, dt, end = _end_state(f, codes)
    made = analysis.produced_between(stores["r2"], "r2", out.down_wall, out.up_wall)
    assert made >= 1, "r2 did not keep mapping while its site was cut off"
    # the cut was real: what r2 made while its site was cut off reached the GCS only after
    made_during = [sid for sid, t in grids["r2"].items()
                   if sid[0] == "r2" and out.down_wall <= t < out.up_wall]
    assert all(grids["gcs"][sid] >= out.up_wall for sid in made_during)
    router_log = (tmp_path / "logs" / "router-b.log").read_text()
    lost = router_log.index("linked to 0 router(s)")  # router B noticed, then linked again
    assert "linked to 2 router(s)" in router_log[lost:]
    catch = analysis.catch_up_after(stores, out.up_wall, SCALE)
    assert catch["after_s"] is not None
    print(f"\nrouted, site B cut off {down_s:.0f} s (robot): r2 made {made} submaps meanwhile; "
          f"every agent held every earlier submap {catch['after_s']:.1f} s after link up; "
          f"{end['items']} items at every agent {end['after_s']:.1f} s after the end; "
          f"{len(grids['gcs'])} closed submaps; disagreement {dt * 100:.2f} cm")
    # no 10 s target here: when the route ends before the catch-up (resync pulls the outage's
    # submaps at the robots' budget, as in the peer mesh) the end waits for the catch-up


def test_routed_fleet_site_router_killed_and_restarted(tmp_path):
    """Site A's router SIGKILLed (r1 loses its only link) and started again 20 s of robot
    time later: the clients reconnect by themselves and the fleet reaches the same end state."""
    require_netns()
    from deploy.netns.fleet import FleetOptions
    from deploy.netns.routed import RoutedFleet

    opts = FleetOptions(duration_s=70.0, robot_durations={"r2": 20.0}, scale=SCALE,
                        budget_bps=40_000.0, cycle={"matcher": False})
    with RoutedFleet(opts, tmp_path) as f:
        t_kill = f.wait_ready(wall_limit_s=120)
        f.kill_router("router-a")
        kill_wall = time.time()
        f.wait_until(t_kill + 20.0, wall_limit_s=30)
        back_wall = time.time()  # from here on the router may route again
        f.restart_router("router-a")
        t_back = f.now()
        converged = f.wait_converged(settle_s=120.0, wall_limit_s=90)
        codes = f.stop()
    assert converged is not None, f"no convergence; last probe {f.history[-1:]}"
    _, grids, dt, end = _end_state(f, codes)
    made_during = [sid for sid, t in grids["r1"].items()
                   if sid[0] == "r1" and kill_wall <= t < back_wall]
    assert made_during, "r1 made nothing while its router was down"
    assert all(grids["gcs"][sid] >= back_wall for sid in made_during)  # the cut was real
    print(f"\nrouted, router-a SIGKILLed for {t_back - t_kill:.0f} s (robot): same items "
          f"everywhere at +{converged - t_back:.1f} s after its restart; {end['items']} items "
          f"at every agent {end['after_s']:.1f} s after the end; {len(grids['gcs'])} closed "
          f"submaps; disagreement {dt * 100:.2f} cm")
