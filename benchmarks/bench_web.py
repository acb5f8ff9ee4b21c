"""The operator's console (``agent/web/``): how fast a map change reaches the page, how much
memory the page takes in Chromium, and what the console costs the GCS.

Three demo runs of the small scenario in one benchmark run, on the same machine:

- **A** ``magicmap demo`` without the console: the GCS's CPU seconds (its summary's
  ``cpu_s``), the baseline;
- **B** the same demo with ``--web`` and a page open in headless Chromium (Debian's, driven
  by Playwright) the whole run: the GCS's CPU against A's, the console's own CPU (what its
  handlers, task and tile worker spent, ``web_cpu_s``), the page's tile latencies (from the
  moment the agent finished a rebuild to the tile drawn in the page, same machine clock);
- **C** a shorter demo held up ``--soak`` seconds with the page open (by default long enough
  for the page to be open 10 minutes): the page's memory sampled every 5 s, and its trend.

**The page's memory** is measured as the Chromium renderer processes' PSS with the console
open minus their PSS with an empty page of the console's own origin (``/static/blank.html``)
in the same tab just before: what the console's page holds (its JS heap, DOM, layout, canvas
backing stores, decoded tiles) beyond what any document of that origin costs the renderer
(~25-30 MB over ``about:blank``, which is shown too). Beside it, from inside the page, the V8
heap used (DevTools protocol) and the bytes of the page's canvases (width x height x 4 of
the map canvas and every tile's, **computed**).

    magicmap bench web [--duration S] [--soak S] [--no-baseline]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks.common import fmt, machine

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _descendants(pid: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in kids.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def _renderer_pss_mb() -> float | None:
    """PSS (MB) of the Chromium renderer processes this process started (the page's)."""
    total, found = 0, False
    for pid in _descendants(os.getpid()):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            if b"--type=renderer" not in cmd:
                continue
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
                    found = True
        except OSError:
            continue
    return total / 1024.0 if found else None


#: bytes of the page's canvases: the map canvas and each tile's (computed: w x h x 4)
_CANVAS_BYTES = ("[...document.querySelectorAll('canvas')].concat([...mm.tiles.values()]"
                 ".map(t => t.canvas).filter(Boolean)).reduce((n, c) => n + 4 * c.width * "
                 "c.height, 0)")


def _gcs_summary(report: dict[str, Any]) -> dict[str, Any]:
    p = Path(report["run_dir"]) / "store" / "gcs.summary.json"
    return json.loads(p.read_text())


def _demo_with_page(opts, soak_s: float, sample_s: float = 5.0) -> dict[str, Any]:
    """Run the demo in a thread and keep a page open on its console from the moment it is up
    until the demo ends; sample the page's memory meanwhile."""
    from playwright.sync_api import sync_playwright

    from agent.demo.demo import run_demo

    lines: list[str] = []
    opts.progress = lines.append
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("report", run_demo(opts)), daemon=True)
    t0 = time.time()
    th.start()
    url = None
    while url is None and th.is_alive():
        url = next((ln.split(" at ", 1)[1] for ln in lines if "operator's console at" in ln),
                   None)
        time.sleep(0.2)
    if url is None:
        th.join()
        raise RuntimeError("the demo never printed the console's URL")
    samples: list[dict[str, float]] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        cdp = page.context.new_cdp_session(page)
        cdp.send("Performance.enable")
        page.goto("about:blank")  # the same browser's renderer with no document
        time.sleep(2.0)
        out["about_blank"] = {"pss_mb": _renderer_pss_mb()}
        for _ in range(120):  # the console comes up with the GCS, a few seconds after launch
            try:  # the baseline: an empty document of the console's origin, same tab
                page.goto(url.rstrip("/") + "/static/blank.html")
                break
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.5)
        time.sleep(3.0)
        m = {x["name"]: x["value"] for x in cdp.send("Performance.getMetrics")["metrics"]}
        out["blank"] = {"js_heap_mb": m["JSHeapUsedSize"] / 2**20, "pss_mb": _renderer_pss_mb()}
        page.goto(url)
        opened = time.time()
        while th.is_alive():
            time.sleep(sample_s)
            try:
                m = {x["name"]: x["value"] for x in cdp.send("Performance.getMetrics")["metrics"]}
                pss = _renderer_pss_mb()
                samples.append({"t_s": round(time.time() - opened, 1),
                                "js_heap_mb": m["JSHeapUsedSize"] / 2**20,
                                "dom_nodes": m.get("Nodes", 0),
                                "pss_mb": pss or float("nan"),
                                "page_mb": (pss - out["blank"]["pss_mb"]
                                            if pss and out["blank"]["pss_mb"] else float("nan")),
                                "canvas_mb": page.evaluate(_CANVAS_BYTES) / 2**20,
                                "tiles": page.evaluate("mm.tiles.size"),
                                "messages": page.evaluate("mm.messages")})
                n, lat = page.evaluate("[mm.latencyN, mm.latencies.slice()]")
                new = min(n - out.get("latency_n", 0), len(lat))
                out["latencies_all"] = out.get("latencies_all", []) + (lat[-new:] if new else [])
                out["latency_n"] = n
            except Exception:  # noqa: BLE001 - the console went down with the demo
                break
        try:
            out["cut_ms"] = page.evaluate("mm.cutMs.slice()")
        except Exception:  # noqa: BLE001
            out["cut_ms"] = []
        browser.close()
    th.join()
    out["samples"] = samples
    out["wall_s"] = time.time() - t0
    return out


def _trend(samples: list[dict[str, float]], key: str) -> dict[str, float | None]:
    import numpy as np

    pts = [(s["t_s"], s[key]) for s in samples if s.get(key) == s.get(key)]
    if len(pts) < 3:
        return {"first": None, "last": None, "max": None, "slope_mb_per_min": None}
    t, v = np.array(pts).T
    half = t >= t[len(t) // 2]  # the second half: after the first tiles and the graph arrived
    slope = float(np.polyfit(t[half], v[half], 1)[0]) * 60.0 if half.sum() >= 2 else None
    return {"first": float(v[0]), "last": float(v[-1]), "max": float(v.max()),
            "slope_mb_per_min": slope,
            "at_10_min_mb": (float(v[-1]) + slope * max(0.0, 10 - t[-1] / 60.0))
            if slope is not None else None}


def run(argv: list[str]) -> dict[str, Any]:
    from agent.demo.demo import DemoOptions, run_demo

    ap = argparse.ArgumentParser(prog="magicmap bench web")
    ap.add_argument("--duration", type=float, default=None,
                    help="robot seconds of runs A and B (default the scenario's 154)")
    ap.add_argument("--soak", type=float, default=560.0,
                    help="wall seconds run C holds the fleet up after its 60 s demo, with "
                    "the page open (default: the page is open 10 minutes)")
    ap.add_argument("--no-baseline", action="store_true", help="skip run A")
    args = ap.parse_args(argv)
    res: dict[str, Any] = {"machine": machine(), "duration": args.duration, "soak_s": args.soak}

    def quiet(_s: str) -> None:
        pass

    common = {"scenario": "small", "duration_s": args.duration, "runs_dir": ROOT / "runs"}
    if not args.no_baseline:
        a = run_demo(DemoOptions(**common, progress=quiet))
        s = _gcs_summary(a)
        res["A"] = {"wall_s": a["wall_s"], "gcs_cpu_s": s.get("cpu_s"),
                    "gcs_wall_s": s["stats"]["wall_s"], "converged": a.get("converged_at_s")}
    b = _demo_with_page(DemoOptions(**common, web_port=_free_port()), 0.0)
    s = _gcs_summary(b["report"])
    lat = b.get("latencies_all") or []
    res["B"] = {"wall_s": b["report"]["wall_s"], "gcs_cpu_s": s.get("cpu_s"),
                "gcs_wall_s": s["stats"]["wall_s"], "console_cpu_s": s.get("web_cpu_s"),
                "console_cpu_parts": s.get("web_cpu_parts"),
                "converged": b["report"].get("converged_at_s"),
                "cut_ms_median": statistics.median(b["cut_ms"]) if b.get("cut_ms") else None,
                "latency_ms": {"n": len(lat),
                               "median": statistics.median(lat) if lat else None,
                               "p95": sorted(lat)[int(0.95 * (len(lat) - 1))] if lat else None,
                               "max": max(lat) if lat else None},
                "memory": {"js_heap": _trend(b["samples"], "js_heap_mb"),
                           "pss": _trend(b["samples"], "pss_mb"),
                           "page": _trend(b["samples"], "page_mb"),
                           "canvas": _trend(b["samples"], "canvas_mb"),
                           "blank": b.get("blank"), "about_blank": b.get("about_blank")}}
    if args.soak > 0:
        c = _demo_with_page(DemoOptions(scenario="small", duration_s=60.0,
                                        runs_dir=ROOT / "runs", web_port=_free_port(),
                                        hold_s=args.soak), args.soak)
        res["C"] = {"page_open_s": c["samples"][-1]["t_s"] if c["samples"] else 0.0,
                    "samples": c["samples"],
                    "memory": {"js_heap": _trend(c["samples"], "js_heap_mb"),
                               "pss": _trend(c["samples"], "pss_mb"),
                               "page": _trend(c["samples"], "page_mb"),
                               "canvas": _trend(c["samples"], "canvas_mb"),
                               "blank": c.get("blank")}}
    return res


def _f(v: Any, nd: int = 2) -> str:
    return fmt(v, nd)


def markdown(res: dict[str, Any]) -> str:
    a, b, c = res.get("A"), res["B"], res.get("C")
    lines = ["The small demo (GCS + 3 robots as processes, 3x clock); the page is open in "
             "headless Chromium (Debian's, Playwright) from the moment the console is up. "
             "Targets from issue 21.", "",
             "| figure | measured | baseline / target |", "|---|---|---|"]
    lat = b["latency_ms"]
    lines.append(f"| map change: agent's rebuild done -> tile drawn in the page (ms, median / "
                 f"p95 / max of {lat['n']} tiles, run B) | {_f(lat['median'], 0)} / "
                 f"{_f(lat['p95'], 0)} / {_f(lat['max'], 0)} | target <= 1000 |")
    lines.append(f"| of it: the agent cutting and encoding the changed tiles (ms, median of the "
                 f"last rebuilds) | {_f(b.get('cut_ms_median'), 0)} | |")
    if a:
        cpu_a, cpu_b = a["gcs_cpu_s"], b["gcs_cpu_s"]
        ua, ub = cpu_a / a["gcs_wall_s"], cpu_b / b["gcs_wall_s"]
        lines.append(f"| GCS CPU seconds, with the console and a page (B) / without (A), same "
                     f"demo | {_f(cpu_b, 1)} / {_f(cpu_a, 1)} ({_f(100 * (cpu_b / cpu_a - 1), 1)}"
                     f" %) | target <= +5 % |")
        lines.append(f"| GCS CPU per wall second B / A (cores) | {_f(ub, 3)} / {_f(ua, 3)} "
                     f"({_f(100 * (ub / ua - 1), 1)} %) | |")
        lines.append(f"| demo wall time B / A (s) | {_f(b['wall_s'], 1)} / {_f(a['wall_s'], 1)}"
                     " | |")
    if b.get("console_cpu_s") is not None:
        lines.append(f"| of B's GCS CPU: the console's own (handlers, task, tile worker) | "
                     f"{_f(b['console_cpu_s'], 2)} s = "
                     f"{_f(100 * b['console_cpu_s'] / b['gcs_cpu_s'], 2)} % of the GCS's CPU, "
                     f"{_f(100 * b['console_cpu_s'] / b['gcs_wall_s'], 2)} % of one core | "
                     f"target <= 5 % |")
        parts = b.get("console_cpu_parts") or {}
        lines.append("| of the console's: " + ", ".join(sorted(parts)) + " (s) | "
                     + " / ".join(_f(parts[k], 3) for k in sorted(parts)) + " | |")
    mb = b["memory"]
    blank = mb.get("blank") or {}
    lines.append(f"| **the page's memory** during run B: renderer PSS over an empty page of the "
                 f"console's origin, first / max / last (MB) | {_f(mb['page']['first'], 1)} / "
                 f"**{_f(mb['page']['max'], 1)}** / {_f(mb['page']['last'], 1)} | target < 50 |")
    lines.append(f"| of it, inside the page: V8 heap used / canvases (computed) max (MB) | "
                 f"{_f(mb['js_heap']['max'], 1)} / {_f(mb['canvas']['max'], 1)} | |")
    lines.append(f"| renderer PSS during run B first / max / last (MB) | "
                 f"{_f(mb['pss']['first'], 1)} / {_f(mb['pss']['max'], 1)} / "
                 f"{_f(mb['pss']['last'], 1)} | the baseline: empty page of the origin "
                 f"{_f(blank.get('pss_mb'), 1)} MB; about:blank "
                 f"{_f((mb.get('about_blank') or {}).get('pss_mb'), 1)} MB |")
    if c:
        mc = c["memory"]
        lines.append(f"| run C, page open {_f(c['page_open_s'], 0)} s: **the page's memory** "
                     f"max / last (MB), trend over the second half (MB/min) | "
                     f"**{_f(mc['page']['max'], 1)}** / {_f(mc['page']['last'], 1)}, "
                     f"{_f(mc['page']['slope_mb_per_min'], 3)} | target < 50 over 10 min |")
        lines.append(f"| run C: V8 heap used max / last (MB), trend (MB/min); canvases max (MB, "
                     f"computed) | {_f(mc['js_heap']['max'], 1)} / {_f(mc['js_heap']['last'], 1)}"
                     f", {_f(mc['js_heap']['slope_mb_per_min'], 3)}; "
                     f"{_f(mc['canvas']['max'], 1)} | |")
        lines.append(f"| run C: renderer PSS max / last (MB), trend (MB/min) | "
                     f"{_f(mc['pss']['max'], 1)} / {_f(mc['pss']['last'], 1)}, "
                     f"{_f(mc['pss']['slope_mb_per_min'], 3)} | baseline "
                     f"{_f((mc.get('blank') or {}).get('pss_mb'), 1)} MB |")
    lines += ["", "A and B are one run each on a shared 2-core machine: their CPU difference "
              "is within the run-to-run noise of the demo itself (the robots' front-ends and "
              "the matcher share the same cores); the console's own CPU, measured inside the "
              "GCS in the same run, is the sharper figure. Latency is measured on one machine "
              "clock (the agent's stamp taken when its rebuild finished, the page's when the "
              "tile was drawn)."]
    return "\n".join(lines)
