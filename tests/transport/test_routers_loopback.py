"""The shipped ``deploy/routers/`` deployment as a user runs it on one machine:
``python deploy/launch.py deploy/routers/*.toml`` with fleet keys from ``magicmap keys new``
(every envelope signed and checked through the routers), three ``magicmap router`` processes
on loopback /24s and the agents their clients. Only ports, paths, the fleet name and the
robots' route length are changed from the shipped files. The end state: every agent holds
every item, both sites' submaps among them.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from agent.demo.launcher import free_ports
from agent.demo.observer import FleetObserver

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
ROUTERS = ROOT / "deploy" / "routers"


def deployment(tmp: Path) -> tuple[str, list[Path], int]:
    fleet = "rl" + uuid.uuid4().hex[:8]
    port = free_ports(1)[0]  # the routers' one port, on 127.0.1.1, 127.0.2.1 and 127.0.3.1
    out = []
    for p in sorted(ROUTERS.glob("*.toml")):
        text = p.read_text().replace(":7470", f":{port}")
        text = text.replace('name = "routed"', f'name = "{fleet}"')
        text = text.replace('"../../runs/deploy-routed/', f'"{tmp}/')
        text = text.replace("seed = 0\n", "seed = 0\nduration_s = 20.0\n")
        text = text.replace("scale = 1.0", "scale = 4.0").replace("matcher = true",
                                                                  "matcher = false")
        q = tmp / "hosts" / p.name
        q.parent.mkdir(parents=True, exist_ok=True)
        q.write_text(text)
        out.append(q)
    subprocess.run([sys.executable, "-m", "agent.cli", "keys", "new", "--out", str(tmp / "keys"),
                    "--fleet", fleet, "--master", "gcs", "--robot", "r1", "--robot", "r2"],
                   check=True, capture_output=True, timeout=120)
    return fleet, out, port


def settled(obs: FleetObserver) -> tuple[int, ...] | None:
    """Closed-submap counts of gcs, r1, r2 once both robots are done and all three agree."""
    gs = {a: obs.graph(a, timeout_s=3.0, summary=True) for a in ("gcs", "r1", "r2")}
    if any(g is None for g in gs.values()):
        return None
    if not all(gs[r].get("sensors_done") for r in ("r1", "r2")):
        return None
    counts = tuple(gs[a].get("closed_submaps") or 0 for a in gs)
    return counts if len(set(counts)) == 1 and counts[0] > 0 else None


def test_shipped_router_deployment_on_one_machine(tmp_path: Path) -> None:
    from deploy.netns import analysis

    fleet, paths, port = deployment(tmp_path)
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "launch.py"), *map(str, paths),
                             "--sim-start-delay", "8", "--logs", str(logs)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        pids = dict(re.findall(r"([\w-]+) \(pid (\d+)\)", proc.stdout.readline()))
        assert set(pids) == {"router-a", "router-b", "router-gcs", "gcs", "r1", "r2"}
        with FleetObserver(fleet, [f"tcp/127.0.3.1:{port}"], mode="peer") as obs:
            deadline, last, streak = time.monotonic() + 240, None, 0
            while time.monotonic() < deadline and streak < 2:
                assert proc.poll() is None, proc.stdout.read()
                now = settled(obs)
                streak = streak + 1 if now is not None and now == last else 0
                last = now
                time.sleep(2.0)
        assert streak >= 2, f"no common end state; last {last}; logs in {logs}"
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
    stores = analysis.read_stores({a: tmp_path / f"{a}.sqlite" for a in ("gcs", "r1", "r2")})
    missing = analysis.missing_items(stores)
    assert not any(missing.values()), {a: m[:5] for a, m in missing.items()}
    grids = {a: analysis.closed_grids(h) for a, h in stores.items()}
    assert {r for r, _ in grids["gcs"]} == {"r1", "r2"}
    assert len({frozenset(g) for g in grids.values()}) == 1
    router_log = (logs / "router-gcs.log").read_text()
    assert "linked to 2 router(s)" in router_log
    for a in ("gcs", "r1", "r2"):  # signed fleet: nothing refused on the way
        text = (logs / f"{a}.log").read_text()
        assert "roster version" in text and "INSECURE" not in text and "rejected" not in text
    print(f"\nshipped router deployment: {len(grids['gcs'])} closed submaps, "
          f"{len(stores['gcs'])} items in every store")
