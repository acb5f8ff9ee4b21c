"""``magicmap bench choices``: the figures behind the wire and store defaults, measured on what
one simulated robot produces (scenario ``small``, robot r1, 150 s of robot time through its
front-end), each beside the alternative it was chosen over, in the same run:

- the grid zstd level (``agent.runtime.codec.GRID_ZSTD_LEVEL``): bytes and ms per grid
  revision at levels 3, 9, 15 and 19;
- 2-bit trinary packing of the occupancy (``protocol.channels.pack_trinary``) vs raw;
- delta grids (``protocol.grid_delta``): each revision after the first of a submap as a delta
  against the one before, vs the same revisions in full;
- occupancy codings (``trinary2`` the default), bytes per revision and per known cell,
  encode / decode ms: ``trinary2`` + zstd, ``trinary-ctx``, LZMA on one
  code a byte (its literal coder is context-modelled), bz2, zstd with a dictionary trained on
  the first half of the revisions (measured on the second half, both rows), and the adaptive
  context-model bound (computed: what an arithmetic coder with the same 81 contexts reaches);
- changed tiles: each later revision of a submap as only its 32x32 tiles that differ from the
  revision before (a bitmap plus the tiles, one zstd frame), vs delta grids and full grids;
- packed digests (``protocol.digest.Digest.packed_of``): the robot's bucket listed vs packed;
- the store's ``synchronous="NORMAL"`` (``agent.store.Store``) vs ``FULL``: ms per put.

    magicmap bench choices [--scenario small] [--robot r1] [--duration 150]
"""

from __future__ import annotations

import argparse
import bz2
import lzma
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from scipy.special import gammaln

from agent.runtime.codec import GRID_ZSTD_LEVEL, event_messages
from agent.sim import FleetSimulator, load_scenario
from agent.slam import LocalSlam, LocalSlamOptions, SubmapClosed, SubmapUpdated
from agent.store import Store
from benchmarks.common import machine
from protocol import envelope, grid_delta, trinary_ctx
from protocol.channels import compress_bytes, pack_trinary
from protocol.digest import Digest
from protocol.messages import SubmapGrid

LEVELS = (3, 9, GRID_ZSTD_LEVEL, 19)


def _revisions(scenario: str, robot: str, duration: float):
    """The robot's submap revisions in order, and every message its events turn into."""
    sc = load_scenario(scenario, seed=0)
    sim = FleetSimulator(sc, seed=0)
    slam = LocalSlam(robot, LocalSlamOptions(), datum=sc.datum)
    revisions, outgoing, opened = [], [], {}
    for rd in sim.readings(robot, duration):
        for ev in slam.add(rd):
            if isinstance(ev, SubmapUpdated | SubmapClosed):
                revisions.append(ev.submap)
            outgoing += event_messages("bench", robot, ev, rd.stamp, opened)
    for ev in slam.finish():
        if isinstance(ev, SubmapUpdated | SubmapClosed):
            revisions.append(ev.submap)
    return revisions, outgoing


def _levels(revisions) -> dict[int, dict[str, float]]:
    out = {}
    for level in LEVELS:
        t0 = time.perf_counter()
        sizes = [len(envelope.encode(SubmapGrid.from_submap(sm, level=level), "r1", i, 0.0))
                 for i, sm in enumerate(revisions)]
        ms = (time.perf_counter() - t0) * 1000.0 / len(revisions)
        out[level] = {"bytes": statistics.mean(sizes), "ms": ms}
    return out


def _packing(revisions) -> dict[str, float]:
    packed = [len(SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL).occupancy) for sm in revisions]
    raw = [len(SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL, pack=False).occupancy)
           for sm in revisions]
    return {"packed_bytes": sum(packed), "raw_bytes": sum(raw)}


def _deltas(revisions) -> dict[str, float]:
    full = delta = n = 0
    last: dict[Any, Any] = {}
    for sm in revisions:
        grid = SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL)
        base = last.get(sm.id)
        last[sm.id] = sm
        if base is None:
            continue
        d = grid_delta.make_delta(grid, base, GRID_ZSTD_LEVEL)
        size = len(envelope.encode(grid, "r1", 1, 0.0))
        full += size
        delta += size if d is None else min(size, len(envelope.encode(d, "r1", 1, 0.0)))
        n += 1
    return {"revisions": n, "full_bytes": full, "delta_bytes": delta}


_CODE = np.zeros(256, dtype=np.uint8)
_CODE[128], _CODE[255] = 1, 2
_LZMA = [{"id": lzma.FILTER_LZMA2, "preset": 9, "lc": 4, "lp": 0, "pb": 0}]


def _timed(fn, items) -> tuple[list[Any], float]:
    t0 = time.perf_counter()
    out = [fn(x) for x in items]
    return out, (time.perf_counter() - t0) * 1000.0 / max(len(items), 1)


def _context_bound(codes: np.ndarray) -> float:
    """Bytes an adaptive (Krichevsky-Trofimov) coder over trinary_ctx's 81 contexts needs."""
    h, w = codes.shape
    key = trinary_ctx._contexts(codes).ravel() * 3 + codes.ravel()
    cnt = np.bincount(key, minlength=243).reshape(-1, 3).astype(float)
    bits = (gammaln(cnt.sum(1) + 1.5) - gammaln(1.5)
            - (gammaln(cnt + 0.5).sum(1) - 3 * gammaln(0.5))) / np.log(2)
    return float(bits.sum()) / 8.0


def _codings(revisions) -> dict[str, Any]:
    """Occupancy-channel codings, bytes and ms per revision (same revisions, same run)."""
    occ = [sm.occupancy for sm in revisions]
    known = sum(int(np.count_nonzero(o != 128)) for o in occ)
    rows: dict[str, dict[str, float]] = {}

    def row(name, enc, dec, items=occ, known_cells=known):
        frames, enc_ms = _timed(enc, items)
        _, dec_ms = _timed(dec, list(zip(frames, items, strict=True))) if dec else (0, None)
        total = sum(len(f) for f in frames)
        rows[name] = {"bytes": total / len(items), "bits_per_known": 8 * total / known_cells,
                      "encode_ms": enc_ms, "decode_ms": dec_ms}

    dz = zstandard.ZstdDecompressor()
    row("trinary2 + zstd (the default)",
        lambda o: compress_bytes(pack_trinary(o), GRID_ZSTD_LEVEL),
        lambda fo: dz.decompress(fo[0]))
    row("trinary-ctx (decoded, not sent by default)",
        lambda o: trinary_ctx.encode(o, GRID_ZSTD_LEVEL),
        lambda fo: trinary_ctx.decode(fo[0], *fo[1].shape))
    row("LZMA2, one code a byte", lambda o: lzma.compress(
        _CODE[o].tobytes(), format=lzma.FORMAT_RAW, filters=_LZMA),
        lambda fo: lzma.decompress(fo[0], format=lzma.FORMAT_RAW, filters=_LZMA))
    row("bz2, trinary2", lambda o: bz2.compress(pack_trinary(o), 9),
        lambda fo: bz2.decompress(fo[0]))
    bound = sum(_context_bound(_CODE[o]) for o in occ)
    rows["context-model bound (computed)"] = {"bytes": bound / len(occ),
                                              "bits_per_known": 8 * bound / known,
                                              "encode_ms": None, "decode_ms": None}
    half = len(occ) // 2
    test = occ[half:]
    test_known = sum(int(np.count_nonzero(o != 128)) for o in test)
    try:
        trained = zstandard.train_dictionary(
            4096, [pack_trinary(o) for o in occ[:half]], level=GRID_ZSTD_LEVEL)
        cz = zstandard.ZstdCompressor(level=GRID_ZSTD_LEVEL, dict_data=trained)
        dd = zstandard.ZstdDecompressor(dict_data=trained)
        row("zstd, trained 4 kB dictionary (2nd half)", lambda o: cz.compress(pack_trinary(o)),
            lambda fo: dd.decompress(fo[0]), test, test_known)
    except zstandard.ZstdError as exc:  # too few samples to train on
        rows["zstd, trained 4 kB dictionary (2nd half)"] = {"error": str(exc)}
    row("trinary2 + zstd (2nd half)", lambda o: compress_bytes(pack_trinary(o), GRID_ZSTD_LEVEL),
        None, test, test_known)
    return {"known_cells": known, "rows": rows}


def _tiles(revisions, tile: int = 32) -> dict[str, float]:
    """Later revisions as only their changed tiles, vs the delta grids and in full."""
    tiles = delta = full = n = 0
    last: dict[Any, Any] = {}
    for sm in revisions:
        base = last.get(sm.id)
        last[sm.id] = sm
        if base is None:
            continue
        grid = SubmapGrid.from_submap(sm, GRID_ZSTD_LEVEL)
        h, w = sm.shape
        occ = grid_delta.recut(base.occupancy, base.origin, sm.origin, sm.resolution, (h, w), 128)
        ver = grid_delta.recut(base.vertical, base.origin, sm.origin, sm.resolution, (h, w), 0)
        if occ is None or ver is None:
            continue
        th, tw = -(-h // tile), -(-w // tile)
        diff = np.zeros((th * tile, tw * tile), dtype=bool)
        diff[:h, :w] = (occ != sm.occupancy) | (ver != sm.vertical)
        changed = diff.reshape(th, tile, tw, tile).any(axis=(1, 3))
        pad_o = np.full((th * tile, tw * tile), 128, np.uint8)
        pad_v = np.zeros_like(pad_o)
        pad_o[:h, :w], pad_v[:h, :w] = sm.occupancy, sm.vertical
        blocks = [(pad_o[i * tile:(i + 1) * tile, j * tile:(j + 1) * tile],
                   pad_v[i * tile:(i + 1) * tile, j * tile:(j + 1) * tile])
                  for i, j in zip(*np.nonzero(changed), strict=True)]
        body = np.packbits(changed).tobytes() + b"".join(
            pack_trinary(o) + v.tobytes() for o, v in blocks)
        head = len(envelope.encode(grid, "r1", 1, 0.0)) - len(grid.occupancy) - len(grid.vertical)
        tiles += head + len(compress_bytes(body, GRID_ZSTD_LEVEL))
        d = grid_delta.make_delta(grid, base, GRID_ZSTD_LEVEL)
        size = len(envelope.encode(grid, "r1", 1, 0.0))
        full += size
        delta += size if d is None else min(size, len(envelope.encode(d, "r1", 1, 0.0)))
        n += 1
    return {"revisions": n, "tiles_bytes": tiles, "delta_bytes": delta, "full_bytes": full}


def _digest(outgoing, fleet_prefix: str) -> dict[str, float]:
    entries = {o.key: i + 1 for i, o in enumerate(outgoing)}
    prefix = fleet_prefix
    listed = Digest.of("r1", 0.0, entries, prefix=prefix)
    packed = Digest.packed_of("r1", 0.0, entries, prefix=prefix)
    return {"items": len(entries),
            "listed_bytes": len(envelope.encode(listed, "r1", 1, 0.0)),
            "packed_bytes": len(envelope.encode(packed, "r1", 1, 0.0))}


def _store(outgoing, puts: int = 200) -> dict[str, float]:
    payloads = [(o.key, envelope.encode(o.body, "r1", i + 1, 0.0))
                for i, o in enumerate(outgoing[:puts])]
    out = {}
    for mode in ("NORMAL", "FULL"):
        with tempfile.TemporaryDirectory() as d, Store(Path(d) / "s.sqlite",
                                                       synchronous=mode) as st:
            t0 = time.perf_counter()
            for i, (key, data) in enumerate(payloads):
                st.put(key, i + 1, data)
            out[mode] = (time.perf_counter() - t0) * 1000.0 / len(payloads)
    return out


def run(argv: list[str]) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="magicmap bench choices")
    ap.add_argument("--scenario", default="small")
    ap.add_argument("--robot", default="r1")
    ap.add_argument("--duration", type=float, default=150.0)
    a = ap.parse_args(argv)
    revisions, outgoing = _revisions(a.scenario, a.robot, a.duration)
    if not revisions:
        raise SystemExit(f"bench choices: robot {a.robot} made no submap in {a.duration} s")
    prefix = outgoing[0].key.split("/robots/")[0] + f"/robots/{a.robot}/"
    return {"machine": machine(), "scenario": a.scenario, "robot": a.robot,
            "duration_s": a.duration, "revisions": len(revisions),
            "submaps": len({sm.id for sm in revisions}),
            "levels": _levels(revisions), "packing": _packing(revisions),
            "deltas": _deltas(revisions), "codings": _codings(revisions),
            "tiles": _tiles(revisions), "digest": _digest(outgoing, prefix),
            "store_ms_per_put": _store(outgoing)}


def markdown(r: dict[str, Any]) -> str:
    lv, pk, dl, dg, st = r["levels"], r["packing"], r["deltas"], r["digest"], \
        r["store_ms_per_put"]
    tl = r["tiles"]
    chosen = lv[GRID_ZSTD_LEVEL]
    others = ", ".join(f"level {k}: {v['bytes'] / 1000:.2f} kB in {v['ms']:.1f} ms"
                       for k, v in lv.items() if k != GRID_ZSTD_LEVEL)
    def pct(part: float, whole: float) -> float:
        return 100.0 * (1.0 - part / whole) if whole else 0.0

    lines = [
        f"Scenario `{r['scenario']}`, robot {r['robot']}, {r['duration_s']:.0f} s of robot time: "
        f"{r['revisions']} grid revisions of {r['submaps']} submaps.", "",
        "| choice (code) | measured | alternative, same run |", "|---|---|---|",
        f"| grid zstd level {GRID_ZSTD_LEVEL} (`codec.GRID_ZSTD_LEVEL`) | "
        f"{chosen['bytes'] / 1000:.2f} kB in {chosen['ms']:.1f} ms per grid envelope | "
        f"{others} |",
        f"| 2-bit trinary packing (`channels.pack_trinary`) | occupancy "
        f"{pk['packed_bytes'] / 1000:.1f} kB ({pct(pk['packed_bytes'], pk['raw_bytes']):.0f} % "
        f"less) | raw {pk['raw_bytes'] / 1000:.1f} kB |",
        f"| delta grids (`protocol.grid_delta`), {dl['revisions']} later revisions | "
        f"{dl['delta_bytes'] / 1000:.1f} kB ({pct(dl['delta_bytes'], dl['full_bytes']):.0f} % "
        f"less) | in full {dl['full_bytes'] / 1000:.1f} kB |",
        f"| changed 32x32 tiles only, same {tl['revisions']} revisions (not built) | "
        f"{tl['tiles_bytes'] / 1000:.1f} kB | delta grids {tl['delta_bytes'] / 1000:.1f} kB, "
        f"in full {tl['full_bytes'] / 1000:.1f} kB |",
        f"| packed digest (`Digest.packed_of`), the robot's {dg['items']} items | "
        f"{dg['packed_bytes'] / 1000:.2f} kB | listed {dg['listed_bytes'] / 1000:.2f} kB |",
        f"| store `synchronous=\"NORMAL\"` (`agent.store`) | {st['NORMAL']:.2f} ms per put | "
        f"`FULL` {st['FULL']:.2f} ms per put |",
    ]
    lines += ["", f"Occupancy codings, {r['codings']['known_cells']} known cells in all "
              "(`trinary2` the default):", "",
              "| coding | bytes per revision | bits per known cell | encode ms | decode ms |",
              "|---|---|---|---|---|"]
    def ms(v):
        return "-" if v is None else f"{v:.1f}"
    for name, row in r["codings"]["rows"].items():
        if "error" in row:
            lines.append(f"| {name} | {row['error']} | | | |")
            continue
        lines.append(f"| {name} | {row['bytes']:.0f} | {row['bits_per_known']:.3f} | "
                     f"{ms(row['encode_ms'])} | {ms(row['decode_ms'])} |")
    return "\n".join(lines)
