"""What security costs: time per message and bytes on the demo's wire.

Figures, each beside its baseline measured in the same run:

* per message kind (the demo's: submap meta, grid, constraint, pose, lockdown, digest),
  ``sign_verify_us``: the time signing (Ed25519) plus opening against the roster
  (signature, policy, replay window) adds to encoding plus decoding the same message unsigned,
  median of ``--repeats`` passes over ``--n`` messages, on one core (the agent's event loop is
  one thread); target <= 200 us. ``sign_us`` and ``verify_us`` split it. Measured with the
  Ed25519 backend agents use (libsodium, PyNaCl) and, as the baseline in the same run, with
  OpenSSL's (``cryptography``); beside each, the backend's sign and verify calls alone.
* ``traffic``: the busiest robot's kbit per robot second (the demo report's
  ``kbit_per_s_per_robot``) and the whole fleet's, of ``magicmap demo`` run keyed (every
  envelope signed, mTLS links) against the same demo run ``--insecure`` right before it;
  target <= +5 %. Skipped with ``--no-demo``. Besides it, **computed**: the 68 bytes a
  signature adds per envelope times the envelopes each robot published, over the insecure
  run's bytes, and the same with frames (``protocol.frames``: one 66-byte signature per frame,
  68 per message sent alone), from the keyed run's frame counts.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from agent.security.material import load_fleet_roster, load_signer, new_fleet_material
from agent.security.signing import FleetGate, Signer
from benchmarks.common import machine
from protocol import envelope, keys
from protocol.examples import example_keyed
from protocol.messages import Constraint

TARGET_US = 200.0
#: the Ed25519 backends measured: OpenSSL (``cryptography``, the baseline) and libsodium
#: (PyNaCl), which agents use
BACKENDS = ("openssl", "libsodium")
TARGET_TRAFFIC = 0.05
#: what a signature adds to a frame (protocol.frames): 64 bytes and a 2-byte bin header
SIG_ON_FRAME = 66
#: envelopes per frame in the frame-path timing: about the demo robots' mean
FRAME_OF = 3
FLEET = "b"


def _sender(key: str, msg) -> str:
    p = keys.parse(key)
    if p.kind is keys.Kind.LOCKDOWN:
        return "gcs"
    if p.kind in (keys.Kind.OPERATOR_CONSTRAINT, keys.Kind.OPERATOR_SWITCH):
        return "ops"
    if p.kind is keys.Kind.AGENT_DIGEST:
        return p.agent
    return msg.origin if isinstance(msg, Constraint) else p.robot


def _timed(n: int, msg, key: str, sender: str, signer, gate) -> dict[str, tuple[float, float]]:
    """CPU and wall us per message of: plain encode, plain decode, signed encode, open."""
    marks = [(time.process_time(), time.perf_counter())]
    plain = [envelope.encode(msg, sender, i + 1, 1.0) for i in range(n)]
    marks.append((time.process_time(), time.perf_counter()))
    for data in plain:
        envelope.decode(data, key_expr=key)
    marks.append((time.process_time(), time.perf_counter()))
    signed = [envelope.encode(msg, sender, i + 1, 1.0, signer=signer) for i in range(n)]
    marks.append((time.process_time(), time.perf_counter()))
    for data in signed:
        gate.open(data, key, "live")
    marks.append((time.process_time(), time.perf_counter()))
    return {name: ((marks[i + 1][0] - marks[i][0]) / n * 1e6,
                   (marks[i + 1][1] - marks[i][1]) / n * 1e6)
            for i, name in enumerate(("enc", "dec", "sign", "open"))}


def _raw(n: int, signer, data: bytes) -> tuple[float, float]:
    """The floor: the backend's Ed25519 sign and verify alone on ``data`` (us CPU each)."""
    from agent.security.signing import _verify_fn

    verify = _verify_fn(signer.public, signer.backend)
    sig = signer(data)
    t0 = time.process_time()
    for _ in range(n):
        signer(data)
    t1 = time.process_time()
    for _ in range(n):
        verify(sig, data)
    t2 = time.process_time()
    return (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6


def framed(n: int, repeats: int) -> dict:
    """The frame path (``protocol.frames``) per envelope: each envelope signed (what the
    sender stores), sealed ``FRAME_OF`` at a time under one more signature, opened and each
    envelope checked by the receiver's gate; beside the plain path (encode, decode) of the
    same envelopes, median of ``repeats`` passes over ``n`` frames, libsodium."""
    from protocol import frames

    tmp = Path(tempfile.mkdtemp(prefix="bench-security-frames-"))
    mat = new_fleet_material(tmp / "keys", FLEET, {"r1": "robot"})
    signer = load_signer(mat.signing_key("r1"), "r1")
    mix = [(k, m) for k, m in example_keyed(FLEET) if _sender(k, m) == "r1"][:FRAME_OF]
    prefix = keys.fleet_prefix(FLEET)
    plain_t, framed_t = [], []
    for _ in range(repeats):
        gate = FleetGate(load_fleet_roster(mat.root))
        t0 = time.process_time()
        for i in range(n):
            for j, (k, msg) in enumerate(mix):
                envelope.decode(envelope.encode(msg, "r1", i * len(mix) + j + 1, 1.0),
                                key_expr=k)
        t1 = time.process_time()
        for i in range(n):
            entries = [(k, envelope.encode(msg, "r1", i * len(mix) + j + 1, 1.0,
                                           signer=signer)) for j, (k, msg) in enumerate(mix)]
            for k, data in frames.open_frame(frames.seal("r1", prefix, entries, signer),
                                             prefix)[1]:
                gate.open(data, k, "live")
        t2 = time.process_time()
        plain_t.append((t1 - t0) / (n * len(mix)) * 1e6)
        framed_t.append((t2 - t1) / (n * len(mix)) * 1e6)
    plain_us, framed_us = statistics.median(plain_t), statistics.median(framed_t)
    return {"kinds": [keys.parse(k).kind.value for k, _ in mix], "plain_us": plain_us,
            "framed_us": framed_us, "sign_verify_us": framed_us - plain_us}


def per_message(n: int, repeats: int) -> dict:
    """Per kind and backend (``BACKENDS``: OpenSSL, the baseline, and libsodium, what agents
    use), the medians over ``repeats`` passes, the passes of the two interleaved."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-security-"))
    msgs = example_keyed(FLEET)
    roles = {"gcs": "master", "ops": "operator"}
    for k, m in msgs:
        s = _sender(k, m)
        roles.setdefault(s, "robot")
    mat = new_fleet_material(tmp / "keys", FLEET, roles)
    keys_ = {a: load_signer(mat.signing_key(a), a)._key for a in roles}
    out: dict[str, dict] = {}
    for k, msg in msgs:
        kind = keys.parse(k).kind.value
        if kind in out:
            continue
        sender = _sender(k, msg)
        rows: dict[str, dict[str, list[float]]] = {b: {} for b in BACKENDS}
        for _ in range(repeats):
            for backend in BACKENDS:
                signer = Signer(sender, keys_[sender], backend=backend)
                gate = FleetGate(load_fleet_roster(mat.root), backend=backend)
                r = rows[backend]
                for name, (cpu, wall) in _timed(n, msg, k, sender, signer, gate).items():
                    r.setdefault(name, []).append(cpu)
                    r.setdefault(name + "_wall", []).append(wall)
                sb = envelope.signing_bytes([1, kind, sender, 1, 1.0],
                                            envelope.encode(msg, sender, 1, 1.0))
                raw_sign, raw_verify = _raw(n, signer, sb)
                r.setdefault("raw_sign", []).append(raw_sign)
                r.setdefault("raw_verify", []).append(raw_verify)
        signer = Signer(sender, keys_[sender])
        entry = {"bytes_unsigned": len(envelope.encode(msg, sender, 1, 1.0)),
                 "bytes_signed": len(envelope.encode(msg, sender, 1, 1.0, signer=signer))}
        for backend in BACKENDS:
            med = {name: statistics.median(v) for name, v in rows[backend].items()}
            plain_us, secured_us = med["enc"] + med["dec"], med["sign"] + med["open"]
            entry[backend] = {
                "plain_us": plain_us, "secured_us": secured_us,
                "sign_verify_us": secured_us - plain_us,
                "sign_us": med["sign"] - med["enc"], "verify_us": med["open"] - med["dec"],
                "sign_verify_wall_us": (med["sign_wall"] + med["open_wall"]
                                        - med["enc_wall"] - med["dec_wall"]),
                "ed25519_us": med["raw_sign"] + med["raw_verify"],
                "ed25519_sign_us": med["raw_sign"], "ed25519_verify_us": med["raw_verify"]}
        out[kind] = entry
    return out


def demo_traffic(duration: float | None) -> dict:
    from agent.demo.demo import DemoOptions, run_demo

    runs = Path(tempfile.mkdtemp(prefix="bench-security-demo-"))
    out = {}
    for name, insecure in (("insecure", True), ("keyed", False)):
        r = run_demo(DemoOptions(duration_s=duration, runs_dir=runs, insecure=insecure,
                                 progress=lambda s: None))
        robots = [a for a in r["traffic"] if a.startswith("r")]
        fleet_kbit = sum(r["traffic"][a]["kbit_per_s"] for a in r["traffic"])
        messages = {a: sum(v["messages"] for v in r["traffic"][a]["emitted"].values())
                    for a in robots}
        bytes_ = {a: r["traffic"][a]["sent_bytes"] for a in robots}
        # what went out by put (key kinds without a "reply:"/"query:"/"observer:" prefix): the
        # same data in both runs, where resync's rounds follow the wall clock
        puts = {a: sum(v["bytes"] for k, v in r["traffic"][a].get("by_kind", {}).items()
                       if ":" not in k)
                for a in r["traffic"]}
        frames = {a: r["traffic"][a].get("frames", {"sent": 0, "messages": 0}) for a in robots}
        out[name] = {"frames": frames, "busiest_robot_kbit_per_s": r["kbit_per_s_per_robot"],
                     "fleet_kbit_per_s": fleet_kbit, "robot_messages": messages,
                     "robot_sent_bytes": bytes_, "put_bytes": puts,
                     "complete": r["all_agents_complete"],
                     "rejected": r["rejected_payloads"], "wall_s": r["wall_s"]}
    base, keyed = out["insecure"], out["keyed"]
    out["busiest_robot_ratio"] = keyed["busiest_robot_kbit_per_s"] / base[
        "busiest_robot_kbit_per_s"]
    out["fleet_ratio"] = keyed["fleet_kbit_per_s"] / base["fleet_kbit_per_s"]
    robots = [a for a in base["put_bytes"] if a.startswith("r")]
    out["put_busiest"] = {m: max(out[m]["put_bytes"][a] for a in robots)
                          for m in ("insecure", "keyed")}
    out["put_fleet"] = {m: sum(out[m]["put_bytes"].values()) for m in ("insecure", "keyed")}
    sig = len(envelope.encode(example_keyed(FLEET)[0][1], "r1", 1, 1.0, signer=_any_signer())
              ) - len(envelope.encode(example_keyed(FLEET)[0][1], "r1", 1, 1.0))
    out["computed_signature_share"] = {
        a: sig * base["robot_messages"][a] / max(1, base["robot_sent_bytes"][a])
        for a in base["robot_messages"]}
    out["signature_bytes"] = sig
    # with frames: one signature per frame, one per message that went alone
    kf = out["keyed"]["frames"]
    out["computed_framed_share"] = {
        a: (SIG_ON_FRAME * kf[a]["sent"] + sig * (out["keyed"]["robot_messages"][a]
                                                  - kf[a]["messages"]))
        / max(1, base["robot_sent_bytes"][a]) for a in base["robot_messages"]}
    return out


def _any_signer():
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from agent.security.signing import Signer

    return Signer("r1", Ed25519PrivateKey.generate())


def run(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(prog="magicmap bench security")
    p.add_argument("--n", type=int, default=300, help="messages per kind and pass")
    p.add_argument("--repeats", type=int, default=5, help="passes (the median is reported)")
    p.add_argument("--no-demo", action="store_true", help="skip the two demo runs")
    p.add_argument("--duration", type=float, default=None,
                   help="robot seconds of each demo run (default: the full small scenario)")
    args = p.parse_args(argv)
    res = {"machine": machine(), "load_average": os.getloadavg()[0],
           "per_message": per_message(args.n, args.repeats),
           "framed": framed(args.n, args.repeats), "target_us": TARGET_US}
    if not args.no_demo:
        res["traffic"] = demo_traffic(args.duration)
    res["markdown"] = markdown(res)
    return res


def markdown(r: dict) -> str:
    rows = ["| message | plain encode+decode, us CPU | signed encode+open, us CPU | added, "
            "us CPU (sign / open) | of it: Ed25519 sign + verify alone, us CPU | added, us wall "
            "| added with OpenSSL's Ed25519 (baseline), us CPU | of it: OpenSSL sign + verify "
            "alone | target | bytes unsigned -> signed |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for kind, e in r["per_message"].items():
        v, o = e["libsodium"], e["openssl"]
        rows.append(f"| {kind} | {v['plain_us']:.0f} | {v['secured_us']:.0f} | "
                    f"**{v['sign_verify_us']:.0f}** ({v['sign_us']:.0f} / {v['verify_us']:.0f})"
                    f" | {v['ed25519_us']:.0f} ({v['ed25519_sign_us']:.0f} / "
                    f"{v['ed25519_verify_us']:.0f}) | {v['sign_verify_wall_us']:.0f} | "
                    f"{o['sign_verify_us']:.0f} ({o['sign_us']:.0f} / {o['verify_us']:.0f}) | "
                    f"{o['ed25519_us']:.0f} | <= {TARGET_US:.0f} | "
                    f"{e['bytes_unsigned']} -> {e['bytes_signed']} |")
    worst = max(e["libsodium"]["sign_verify_us"] for e in r["per_message"].values())
    worst_o = max(e["openssl"]["sign_verify_us"] for e in r["per_message"].values())
    text = [f"Signing plus opening (signature, policy, replay window) adds at most "
            f"{worst:.0f} us of CPU time per message over the plain path (one thread), target "
            f"{TARGET_US:.0f} us, with libsodium's Ed25519 (PyNaCl), which agents use; with "
            f"OpenSSL's (`cryptography`), measured in the same run as the baseline, at most "
            f"{worst_o:.0f} us. Wall time beside it (1-minute load average "
            f"{r['load_average']:.1f} on this machine's cores: wall time includes waiting for "
            "one).", "", *rows]
    f = r.get("framed")
    if f:
        text += ["", f"In frames of {len(f['kinds'])} ({', '.join(f['kinds'])}; the sender "
                 "signs each envelope, which it stores, and the frame; the receiver opens the "
                 "frame and checks each envelope with its frame proof, one Ed25519 verify per "
                 f"frame): **{f['sign_verify_us']:.0f} us** of CPU per envelope over the plain "
                 f"path's {f['plain_us']:.0f} us ({f['framed_us']:.0f} us in all), target "
                 f"{TARGET_US:.0f} us."]
    t = r.get("traffic")
    if t:
        b, k = t["insecure"], t["keyed"]
        text += ["", "`magicmap demo` (small scenario), run insecure and then keyed in the same "
                 "benchmark:", "",
                 "| figure | keyed | insecure (baseline) | ratio | target |",
                 "|---|---|---|---|---|",
                 f"| busiest robot, kbit/s per robot second | {k['busiest_robot_kbit_per_s']:.2f} "
                 f"| {b['busiest_robot_kbit_per_s']:.2f} | {t['busiest_robot_ratio']:.3f} | "
                 f"<= {1 + TARGET_TRAFFIC:.2f} |",
                 f"| whole fleet, kbit/s | {k['fleet_kbit_per_s']:.2f} | "
                 f"{b['fleet_kbit_per_s']:.2f} | {t['fleet_ratio']:.3f} | <= "
                 f"{1 + TARGET_TRAFFIC:.2f} |",
                 f"| busiest robot, kB sent by put (no resync answers or queries) | "
                 f"{t['put_busiest']['keyed'] / 1e3:.1f} | {t['put_busiest']['insecure'] / 1e3:.1f}"
                 f" | {t['put_busiest']['keyed'] / max(1, t['put_busiest']['insecure']):.3f} | |",
                 f"| whole fleet, kB sent by put | {t['put_fleet']['keyed'] / 1e3:.1f} | "
                 f"{t['put_fleet']['insecure'] / 1e3:.1f} | "
                 f"{t['put_fleet']['keyed'] / max(1, t['put_fleet']['insecure']):.3f} | |",
                 f"| all agents complete / rejects | {k['complete']} / {k['rejected']} | "
                 f"{b['complete']} / {b['rejected']} | | |", "",
                 "One demo run each: resync's digest rounds follow the wall clock, so the "
                 "totals vary from run to run by several % (a machine under load stretches one "
                 "run more than the other, and a ratio below 1 is that noise); the puts carry "
                 "the same data in both runs and isolate what signing adds, and the computed "
                 "figure is the floor.", "",
                 f"Computed (not measured): {t['signature_bytes']} bytes of signature per "
                 "envelope times the envelopes each robot published would be "
                 + ", ".join(f"{a} {100 * v:.1f} %" for a, v in
                             sorted(t["computed_signature_share"].items()))
                 + " of its bytes in the insecure run (envelopes of "
                 + ", ".join(f"{a} {b['robot_sent_bytes'][a] / max(1, b['robot_messages'][a]):.0f}"
                             for a in sorted(b["robot_messages"]))
                 + " bytes on average); in frames (`protocol.frames`, one signature of "
                 f"{SIG_ON_FRAME} bytes per frame: "
                 + ", ".join(f"{a} {f['messages']} messages in {f['sent']} frames"
                             for a, f in sorted(k["frames"].items()))
                 + ", the rest alone with their own) it is "
                 + ", ".join(f"{a} {100 * v:.1f} %" for a, v in
                             sorted(t["computed_framed_share"].items())) + "."]
    return "\n".join(text)
