"""The demo fleet end to end: ``magicmap demo`` (GCS + robots as separate agent processes over
loopback Zenoh on a shared simulated clock), with and without the dropout fault, and (a
separate option, not the headline) with surveyed start poses.

Figures are the demo report's (``docs/agent.md``), each beside its baseline: the paper's
figure or the issue's target, and, measured in the same run, the ATE the same constraints give
without loop closures (odometry and GPS only) and the ATE of a perfect map placed by the mean
of every usable GPS fix of the same data (what GPS allows).

    magicmap bench demo [--scenario small] [--duration S] [--scale X] [--no-dropout]
                        [--no-survey]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from benchmarks.common import fmt, machine

ROOT = Path(__file__).resolve().parents[1]
TARGET_KBIT_PER_S = 5.0  # issue 20: busiest robot, default demo, at equal map quality
SIGNATURE_BYTES = 68  # an envelope's Ed25519 signature with its framing (docs/protocol.md)

KEYS = ["wall_s", "realtime_factor", "sensors_finished_at_s", "ate_m", "ate_aligned_m",
        "ate_without_loop_closures_m",
        "max_pose_disagreement_m", "kbit_per_s_per_robot", "all_agents_complete", "submaps",
        "constraints", "lockdowns", "map_quality", "timings_ms", "recovery", "converged_at_s",
        "robot_seconds", "clock_scale", "traffic", "ate_split", "gps_average_baseline",
        "surveyed_start", "ate_targets", "disagreement_after_robots", "converged_after_robots_s"]


def run(argv: list[str]) -> dict[str, Any]:
    from agent.demo.demo import DemoOptions, run_demo

    ap = argparse.ArgumentParser(prog="magicmap bench demo")
    ap.add_argument("--scenario", default="small")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--scale", type=float, default=None)
    ap.add_argument("--no-dropout", action="store_true")
    ap.add_argument("--no-survey", action="store_true")
    args = ap.parse_args(argv)
    runs: dict[str, Any] = {"machine": machine(), "scenario": args.scenario}
    variants = [("clean", None, False)]
    if not args.no_dropout:
        variants.append(("dropout", ROOT / "deploy" / "faults" / "dropout.toml", False))
    if not args.no_survey:
        variants.append(("surveyed start", None, True))
    for name, faults, survey in variants:
        r = run_demo(DemoOptions(scenario=args.scenario, duration_s=args.duration,
                                 scale=args.scale, faults=faults, runs_dir=ROOT / "runs",
                                 settle_s=210.0, progress=lambda s: None,
                                 surveyed_start=survey))
        runs[name] = {k: r.get(k) for k in KEYS}
        runs[name]["run_dir"] = r.get("run_dir")
    return runs


#: key kinds of resync's traffic (its replies carry items; its queries ask for digests/items)
ITEM_AND_DIGEST = {"agent_digest", "submap_grid", "submap_meta", "constraint", "lockdown",
                   "operator_constraint", "robots", "master", "operator"}


def _f(v: Any, nd: int = 2) -> str:
    return fmt(v, nd)


def markdown(res: dict[str, Any]) -> str:
    lines = [f"Scenario `{res['scenario']}`: GCS + robots as separate processes over loopback "
             "Zenoh, simulated clock shared by all. Targets from issue 8 (ATE: issue 19); "
             "paper figures from docs/DESIGN.md.", ""]
    cols = [k for k in ("clean", "dropout", "surveyed start") if k in res]
    lines += ["| figure | " + " | ".join(cols) + " | baseline |",
              "|---|" + "---|" * len(cols) + "---|"]

    def row(label: str, get, base: str) -> None:
        lines.append(f"| {label} | " + " | ".join(get(res[c]) for c in cols) + f" | {base} |")

    row("wall time (s)", lambda r: _f(r["wall_s"], 1), "target <= 180 s on 2 cores")
    row("robot seconds / clock scale", lambda r: f"{_f(r['robot_seconds'], 0)} / "
        f"{_f(r['clock_scale'], 1)}x", "")
    row("real-time factor (robot s / wall s)", lambda r: _f(r["realtime_factor"]), "")
    row("robots done with their readings at (clock s)", lambda r: ", ".join(
        _f(v, 0) for v in (r.get("sensors_finished_at_s") or {}).values()),
        "= robot seconds when the machine keeps up")
    def ate_target(r, key="ate_max_m", ok="ate_ok"):
        tg = r.get("ate_targets") or {}
        if tg.get(key) is None:
            return "-"
        return f"<= {_f(tg[key])}: {'met' if tg.get(ok) else 'not met'}"

    row("ATE vs ground truth (m)", lambda r: _f(r["ate_m"]), "")
    row("ATE target (m): 1.1 x what GPS allows; surveyed start 0.05", ate_target,
        "issue 19 (paper 0.57 vs imagery: the long mission's target)")
    row("ATE without loop closures (m, same run)", lambda r: _f(r["ate_without_loop_closures_m"]),
        "baseline")
    row("ATE after rigid alignment (m)", lambda r: _f(r["ate_aligned_m"], 3), "")
    row("aligned ATE target (m), GPS-only runs",
        lambda r: ate_target(r, "aligned_max_m", "aligned_ok"), "issue 19: <= 0.02")

    def split(r):
        sp = r.get("ate_split") or {}
        return (f"{_f(sp.get('offset_m'))} / {_f(sp.get('rotation_deg'), 2)} / "
                f"{_f(sp.get('after_offset_m'))}") if sp else "n/a"

    row("of the ATE: common offset (m) / rotation (deg) / rest after the offset (m)", split, "")
    row("perfect map placed by the mean of all usable GPS fixes (m, same data)",
        lambda r: _f((r.get("gps_average_baseline") or {}).get("ate_m")),
        "what GPS allows")
    row("largest pose disagreement with master at the stop (cm)",
        lambda r: _f(100 * r["max_pose_disagreement_m"]),
        "the stopping rule's: it waits for <= 5")

    def fixed(r):
        d = r.get("disagreement_after_robots") or {}
        return f"{_f(100 * d['max_m'])} (at {_f(d['after_robots_s'], 0)} s)" if d else "n/a"

    row("the same measured 30 s of robot time after the robots finished (cm)", fixed,
        "target <= 5")
    row("end state reached after the robots finished (robot s)",
        lambda r: _f(r.get("converged_after_robots_s"), 0), "")
    def until_stop(r):
        t = r.get("traffic") or {}
        v = [x.get("kbit_per_s_until_stop") for a, x in t.items() if a != "gcs"]
        v = [x for x in v if x is not None]
        return _f(max(v)) if v else "n/a"

    row("traffic, busiest robot (kbit/s per robot second mapped)",
        lambda r: _f(r["kbit_per_s_per_robot"]), f"target <= {TARGET_KBIT_PER_S:.0f} (issue 20); "
        "paper ~10")
    row("the same bytes per clock second until the agents stopped (kbit/s)", until_stop,
        "earlier definition")

    def busiest(r):
        t = {a: x for a, x in (r.get("traffic") or {}).items() if a != "gcs"}
        return max(t.values(), key=lambda x: x.get("kbit_per_s", 0.0)) if t else {}

    def kinds(r, names, prefix=""):
        """kbit/s of the busiest robot's bytes under keys of ``names`` (``prefix`` ``reply:``
        or ``query:`` for what it answered or asked)."""
        b = busiest(r)
        secs = max(float(r.get("robot_seconds") or 0.0), 1e-9)
        n = sum(v["bytes"] for k, v in (b.get("by_kind") or {}).items()
                if k.startswith(prefix) and k[len(prefix):] in names)
        return _f(n * 8 / 1000.0 / secs)

    row("of it: submap grids / metas (kbit/s)", lambda r: f"{kinds(r, {'submap_grid'})} / "
        f"{kinds(r, {'submap_meta'})}", "")
    row("of it: constraints / robot poses (kbit/s)", lambda r: f"{kinds(r, {'constraint'})} / "
        f"{kinds(r, {'robot_pose'})}", "")
    row("of it: resync: replies to peers / own queries (kbit/s)",
        lambda r: f"{kinds(r, ITEM_AND_DIGEST, 'reply:')} / "
        f"{kinds(r, ITEM_AND_DIGEST, 'query:')}", "")

    def revs(r):
        o = busiest(r).get("open_revisions") or {}
        return f"{o.get('published', 'n/a')} / {o.get('superseded', 'n/a')}"

    row("open-submap revisions published / superseded while held, busiest robot", revs,
        "held 2 s (agent.runtime.publish.OPEN_REVISION_HOLD_S)")

    def deltas(r):
        d = busiest(r).get("delta_grids") or {}
        if not d:
            return "n/a"
        return (f"{d.get('sent', 0)}: {_f(d.get('bytes', 0) / 1000.0, 1)} kB for "
                f"{_f(d.get('full_bytes', 0) / 1000.0, 1)} kB")

    row("grid revisions sent as deltas, busiest robot: count, bytes vs the full grids", deltas,
        "the same revisions in full")

    def observer(r):
        t = r.get("traffic") or {}
        v = [x.get("observer_kbit_per_s") for a, x in t.items() if a != "gcs"]
        v = [x for x in v if x is not None]
        return _f(max(v)) if v else "n/a"

    row("besides: answers to the demo's own polls, busiest robot (kbit/s)", observer,
        "not fleet traffic")
    row("every agent holds every item", lambda r: str(r["all_agents_complete"]), "True")
    row("end state reached at (robot s)", lambda r: _f(r["converged_at_s"], 0), "")
    row("submaps / constraints / lockdowns", lambda r: f"{r['submaps']} / {r['constraints']} / "
        f"{r['lockdowns']}", "paper phase 2: 446 / 1703 / -")

    def mq(r):
        q = r.get("map_quality") or {}
        return f"{_f(q.get('precision'))} / {_f(q.get('recall'))}" if q else "n/a"

    row("map occupied precision / recall (0.2 m)", mq, "")

    def gcs_opt(r):
        t = (r.get("timings_ms") or {}).get("gcs", {}).get("optimize", {})
        return f"{_f(t.get('median'), 1)} / {_f(t.get('max'), 1)}"

    row("GCS optimiser ms per cycle (median / max)", gcs_opt, "paper 21 (phase 2)")

    def rec(r):
        items = r.get("recovery") or []
        return ", ".join(_f(x["recovered_after_s"], 1) for x in items) or "-"

    row("catch-up after link return (robot s)", rec, "target <= 10")
    return "\n".join(lines + _bandwidth(res))


def _bandwidth(res: dict[str, Any]) -> list[str]:
    """The clean run's busiest robot against the bandwidth target: its bytes by key kind (the
    profile of a missed target) and the next step."""
    r = res.get("clean")
    if not r or r.get("kbit_per_s_per_robot") is None:
        return []
    rate = float(r["kbit_per_s_per_robot"])
    if rate <= TARGET_KBIT_PER_S:
        return ["", f"Bandwidth target met: busiest robot {rate:.2f} kbit/s <= "
                f"{TARGET_KBIT_PER_S:.0f}."]
    robots = {a: x for a, x in (r.get("traffic") or {}).items() if a != "gcs"}
    if not robots:
        return []
    name, b = max(robots.items(), key=lambda kv: kv[1].get("kbit_per_s", 0.0))
    # fleet traffic only: the answers to the demo's own polls (observer:) are not the robot's
    by_kind = {k: v for k, v in (b.get("by_kind") or {}).items()
               if not k.startswith("observer:")}
    total = max(sum(v["bytes"] for v in by_kind.values()), 1)
    secs = max(float(r.get("robot_seconds") or 0.0), 1e-9)
    lines = ["", f"**Missed: busiest robot ({name}) {rate:.2f} kbit/s > "
             f"{TARGET_KBIT_PER_S:.0f} kbit/s** (clean run). Its fleet bytes by key kind, "
             "this run (the answers to the demo's own polls left out):",
             "", "| kind | kB | kbit/s | share | messages |", "|---|---|---|---|---|"]
    for kind, v in sorted(by_kind.items(), key=lambda kv: -kv[1]["bytes"])[:8]:
        lines.append(f"| `{kind}` | {v['bytes'] / 1000:.1f} | {v['bytes'] * 8 / 1000 / secs:.2f} "
                     f"| {100 * v['bytes'] / total:.0f} % | {v.get('messages', 'n/a')} |")
    grids = by_kind.get("submap_grid", {}).get("bytes", 0) * 8 / 1000 / secs
    n_msgs = sum(v.get("messages", 0) for v in by_kind.values())
    rest = rate - grids
    need = TARGET_KBIT_PER_S - rest
    lines += ["", f"Computed from this run: everything but the grids is {rest:.2f} kbit/s, so "
              + (f"the grids ({grids:.2f} kbit/s) would have to come down to {need:.2f} kbit/s "
                 f"({100 * need / max(grids, 1e-9):.0f} % of today's) to reach the target."
                 if need > 0 else "the other kinds alone are over the target."),
              f"The envelopes' signatures are part of every kind: {n_msgs} fleet messages x "
              f"{SIGNATURE_BYTES} B = {n_msgs * SIGNATURE_BYTES * 8 / 1000 / secs:.2f} kbit/s "
              "(computed; issue 17).",
              "", "Next step: the grids' coding, first: the trinary context coder measured in "
              "the choices section codes them smaller and is not sent by default for its "
              "decode time; then fewer open-submap revisions (each closed submap is sent once, "
              "its open revisions as deltas); then compact fixed-point poses and constraints "
              "for the rest."]
    return lines
