"""The operator's console in a real browser (Debian's headless Chromium, driven by Playwright)
during a shortened demo: the map arrives, one marker per robot sits where the graph query
puts the robot, an operator constraint added through the page reaches every agent, and a
constraint switched off through the page is switched off at every agent.

``MAGICMAP_SCREENSHOT=docs/console.png`` also writes the screenshot the README shows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

import pytest

from agent.demo.observer import FleetObserver
from protocol import keys
from tests.support.transport_helpers import free_port

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
ROBOTS = ("r1", "r2", "r3")


def wait_for(pred, timeout_s: float, what: str, step: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def run_dir_of(runs: Path) -> Path | None:
    dirs = [d for d in runs.iterdir() if (d / "web.token").exists()] if runs.exists() else []
    return dirs[0] if dirs else None


def page_until(page, expr: str, timeout_s: float, arg=None):
    """Poll ``expr`` (a JS function) in the page until it is truthy. (Not Playwright's
    ``wait_for_function``: its in-page polling evaluates strings, which the console's
    Content-Security-Policy forbids, as it should.)"""
    return wait_for(lambda: page.evaluate(expr, arg), timeout_s, expr, step=0.25)


def holds(obs: FleetObserver, agent: str, key: str) -> bool:
    d = obs.digest(agent, timeout_s=5.0)
    return d is not None and key in (d.entries or {})


def console_up(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def test_console_in_chromium_during_the_demo(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), "Debian's chromium is installed by `make test`"
    port = free_port()
    runs = tmp_path / "runs"
    log = (tmp_path / "demo.log").open("w")
    demo = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "demo", "--duration", "30", "--web", str(port),
         "--hold", "150", "--settle", "60", "--runs", str(runs)],
        stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        run_dir = wait_for(lambda: run_dir_of(runs), 30, "the demo's run dir")
        token = (run_dir / "web.token").read_text().strip()
        wait_for(lambda: console_up(port), 60, "the console to answer")
        hosts = [tomllib.loads(p.read_text()) for p in sorted((run_dir / "hosts").glob("*.toml"))]
        fleet = hosts[0]["fleet"]["name"]
        endpoints = [h["zenoh"]["listen"][0] for h in hosts]
        agents = [h["agent"]["id"] for h in hosts]
        # the demo runs secured: the observer speaks as the run's operator identity
        from agent.security.runtime import tool_identity

        ops = tool_identity(run_dir / "keys", fleet, "ops")
        with sync_playwright() as pw, FleetObserver(fleet, endpoints, identity=ops) as obs:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                         args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: m.type == "error" and "Security Policy" in m.text
                    and errors.append(m.text))
            # the page opens while the robots are still mapping
            page.goto(f"http://127.0.0.1:{port}/#token={token}")
            page_until(page, "() => window.mm && mm.tilesDrawn > 0 && !!mm.graph", 60)
            assert "token=" not in page.url  # taken out of the address bar at once

            # the robots done and the fleet converged: the demo holds the fleet up
            wait_for(lambda: "holding the fleet up" in (tmp_path / "demo.log").read_text(),
                     120, "the demo's end state")
            last: dict = {}

            def placed_robots():
                g = obs.graph("gcs", timeout_s=5.0)
                last["graph"] = None if g is None else g.get("robots")
                ok = g and all((g.get("robots") or {}).get(r, {}).get("global") for r in ROBOTS)
                return g if ok else None

            try:
                snap = wait_for(placed_robots, 90, "the graph query's robot poses")
            except AssertionError as err:
                raise AssertionError(f"{err}; last answer: {last}") from None
            page_until(page, "(n) => document.querySelectorAll('#markers g.robot').length === n",
                       30, arg=len(ROBOTS))
            time.sleep(1.5)  # the last pushes (poses, graph after the last optimisation)
            snap = obs.graph("gcs", timeout_s=5.0)
            markers = page.evaluate("""() => [...document.querySelectorAll('#markers g.robot')]
                .map(g => { const r = g.querySelector('circle').getBoundingClientRect();
                            const m = document.getElementById('map').getBoundingClientRect();
                            const [x, y] = mm.screenToWorld(r.left + r.width / 2 - m.left,
                                                            r.top + r.height / 2 - m.top);
                            return {robot: g.dataset.robot, x, y}; })""")
            assert sorted(m["robot"] for m in markers) == list(ROBOTS)  # one marker each
            for m in markers:
                gx, gy, _ = snap["robots"][m["robot"]]["global"]
                err = ((m["x"] - gx) ** 2 + (m["y"] - gy) ** 2) ** 0.5
                assert err < 0.5, (m, snap["robots"][m["robot"]], err)

            # an operator constraint through the page: pick r1/0, place it where it is
            node = next(n for n in snap["nodes"] if (n["robot"], n["seq"]) == ("r1", 0))
            page.select_option("#op-submap", "r1/0")
            sx, sy = page.evaluate("([x, y]) => mm.worldToScreen(x, y)",
                                   [node["pose"][0] + 0.05, node["pose"][1] - 0.05])
            box = page.locator("#map").bounding_box()
            page.keyboard.down("Shift")
            page.mouse.click(box["x"] + sx, box["y"] + sy)
            page.keyboard.up("Shift")
            page.fill("#op-t", f"{node['pose'][2] * 57.29577951308232:.2f}")
            page.click("#op-send")
            page.wait_for_selector("#op-result.ok[data-id]", timeout=15_000)
            cid = page.get_attribute("#op-result", "data-id")
            key = keys.operator_constraint(fleet, cid)
            for agent in agents:
                wait_for(lambda a=agent: holds(obs, a, key), 45, f"{cid} at {agent}", step=1.0)

            # and switched off through the page: every agent holds the switch
            page.wait_for_selector(f'#constraints li[data-id="{cid}"] button', timeout=15_000)
            page.click(f'#constraints li[data-id="{cid}"] button')
            page.wait_for_selector(f'#constraints li.off[data-id="{cid}"]', timeout=15_000)
            skey = keys.operator_switch(fleet, cid)
            for agent in agents:
                wait_for(lambda a=agent: holds(obs, a, skey), 45, f"switch of {cid} at {agent}",
                         step=1.0)

            page.evaluate("document.getElementById('side').scrollTop = 0")
            shot = tmp_path / "console.png"
            page.screenshot(path=str(shot))
            assert shot.stat().st_size > 20_000
            if os.environ.get("MAGICMAP_SCREENSHOT"):
                shutil.copy(shot, os.environ["MAGICMAP_SCREENSHOT"])
            lat = page.evaluate("mm.latencies")
            (tmp_path / "latencies.json").write_text(json.dumps(lat))
            assert not errors, errors
            browser.close()
    finally:
        demo.send_signal(signal.SIGINT)  # the demo stops its agents on the way out
        try:
            demo.wait(60)
        except subprocess.TimeoutExpired:
            demo.kill()
        log.close()
