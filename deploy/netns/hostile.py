"""A hostile publisher: bad payloads on every key of a fleet's key-space, fast, for a bounded time.

``python -m deploy.netns.hostile --fleet F --connect tcp/127.0.0.1:7450 --seconds 5 --rate 2000``

It opens a plain Zenoh session (no liveliness token: it is not a fleet member) and puts, round
robin over every key kind of the key-space (submap metas and grids, constraints, robot poses,
lockdowns, operator constraints, the agents' digest/map/graph keys and liveliness keys, and keys
that are not in the key-space at all) one payload of each hostile **kind**:

* ``garbage`` - random bytes;
* ``truncated`` - a valid envelope cut short;
* ``oversized`` - larger than the decoder accepts (16 MiB + 1; sent at most once a second),
  and a zstd "bomb" grid that claims a huge decompressed size;
* ``wrong-version`` - a valid envelope with protocol version 2;
* ``nan`` - a well-formed envelope whose body holds NaN (poses, information, stamps);
* ``key-mismatch`` - a valid message published on another item's key;
* ``unsigned`` / ``forged`` / ``replay`` - for a fleet with a key: a valid message without a
  tag, with a tag under another key, and (when ``--replay-from`` gives captured envelopes) a
  genuine envelope played back.

Every template is checked against ``protocol.envelope.decode`` before anything is sent, so the
publisher never sends something a correct agent would accept (the point is that agents reject
all of it). It prints one JSON line: messages and bytes sent per kind. Bounded in time
(``--seconds``) and count (``--max-messages``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from collections import Counter
from dataclasses import dataclass

import msgpack

from protocol import envelope, examples, keys
from protocol.envelope import MAX_ENVELOPE_BYTES, PROTOCOL_VERSION
from protocol.errors import DecodeError
from protocol.messages import SubmapGrid

KINDS = ("garbage", "truncated", "oversized", "wrong-version", "nan", "key-mismatch")
AUTH_KINDS = ("unsigned", "forged")


@dataclass(frozen=True)
class Shot:
    kind: str
    key: str
    payload: bytes


def target_keys(fleet: str, robots: list[str], agents: list[str]) -> list[str]:
    """Every key kind of the key-space, on the fleet's real robot and agent names (the
    items an attacker would want to overwrite) and on invented ones, plus non-keys."""
    out: list[str] = []
    for r in [*robots, "intruder"]:
        for seq in (0, 1, 3):
            out += [keys.submap_meta(fleet, r, seq), keys.submap_grid(fleet, r, seq),
                    keys.lockdown(fleet, r, seq)]
        out += [keys.constraint(fleet, r, f"odometry:{r}:0:{r}:1"), keys.robot_pose(fleet, r)]
    out.append(keys.operator_constraint(fleet, "op-1"))
    for a in [*agents, "intruder"]:
        out += [keys.agent_digest(fleet, a), keys.agent_graph(fleet, a), keys.agent_map(fleet, a),
                keys.agent_liveliness(fleet, a)]
    out += [f"magicmap/{fleet}/robots/r1/bogus", f"magicmap/{fleet}/zzz/1",
            f"magicmap/{fleet}/robots/r1/submaps/01/grid"]
    return out


def _head(msg, sender="intruder", seq=1, stamp=1.0, version=PROTOCOL_VERSION, body=None):
    b = body if body is not None else msgpack.packb(msg.model_dump(mode="python"),
                                                    use_bin_type=True)
    return {"v": version, "k": msg.KIND, "s": sender, "n": seq, "t": stamp, "b": b}


def _nan_body(msg) -> bytes:
    d = msg.model_dump(mode="python")
    for f in ("z", "pose", "origin", "global_pose"):
        if d.get(f) is not None:
            d[f] = [math.nan] * len(d[f])
    if "information" in d:
        d["information"] = [[math.nan] * 3 for _ in range(3)]
    for f in ("stamp", "opened", "updated", "resolution", "score"):
        if d.get(f) is not None:
            d[f] = math.nan
    return msgpack.packb(d, use_bin_type=True)


def _bomb(grid: SubmapGrid) -> bytes:
    import zstandard

    # a frame whose header claims 1 GiB; decoders that trust it would allocate that much
    frame = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * 64)
    fake = bytearray(frame)
    d = grid.model_dump(mode="python")
    d["occupancy"] = bytes(fake[:4]) + b"\xe0" + (1 << 30).to_bytes(8, "little") + bytes(
        fake[5:])
    return msgpack.packb(_head(grid, body=msgpack.packb(d, use_bin_type=True)),
                         use_bin_type=True)


class HostileSource:
    """Makes the payloads (pure, no Zenoh): ``shots()`` cycles over keys x kinds forever."""

    def __init__(self, fleet: str, robots: list[str], agents: list[str], seed: int = 0,
                 fleet_key: bytes | None = None, kinds: tuple[str, ...] = KINDS) -> None:
        self.fleet = fleet
        self.rng = random.Random(seed)
        self.fleet_key = fleet_key
        self.keys = target_keys(fleet, robots, agents)
        self.examples = examples.example_keyed(fleet)  # valid messages to corrupt
        self.kinds = tuple(kinds) + (AUTH_KINDS if fleet_key is not None else ())
        self._big = b"\x91" + b"\0" * MAX_ENVELOPE_BYTES  # one byte over the limit
        self._last_big = -math.inf
        self._check_templates()

    def _valid(self, i: int) -> tuple[str, object]:
        return self.examples[i % len(self.examples)]

    def make(self, kind: str, key: str, i: int) -> bytes:
        real_key, msg = self._valid(i)
        seq = 10_000 + i
        if kind == "garbage":
            return os.urandom(self.rng.randint(1, 512))
        if kind == "truncated":
            data = envelope.encode(msg, "intruder", seq, 1.0)
            return data[: self.rng.randint(1, len(data) - 1)]
        if kind == "oversized":
            now = time.monotonic()
            if now - self._last_big >= 1.0:
                self._last_big = now
                return self._big
            grid = next(m for _, m in self.examples if isinstance(m, SubmapGrid))
            return _bomb(grid)
        if kind == "wrong-version":
            return msgpack.packb(_head(msg, seq=seq, version=PROTOCOL_VERSION + 1),
                                 use_bin_type=True)
        if kind == "nan":
            return msgpack.packb(_head(msg, seq=seq, body=_nan_body(msg)), use_bin_type=True)
        if kind == "key-mismatch":
            # a genuine message, but on a key that is not its own (so it must not be applied)
            if key == real_key:
                real_key, msg = self._valid(i + 1)
            return envelope.encode(msg, "intruder", seq, 1.0, key=self.fleet_key)
        if kind == "unsigned":
            return envelope.encode(msg, "intruder", seq, 1.0)
        if kind == "forged":
            return envelope.encode(msg, "intruder", seq, 1.0, key=os.urandom(32))
        raise ValueError(f"unknown hostile kind {kind!r}")

    def _check_templates(self) -> None:
        """Refuse to run if any template would be accepted by a correct decoder."""
        for i, kind in enumerate(self.kinds):
            for key in self.keys:
                if kind == "oversized":
                    continue  # checked once below (building 16 MiB per key is wasteful)
                data = self.make(kind, key, i)
                try:
                    envelope.decode(data, key_expr=key, key=self.fleet_key)
                except DecodeError:
                    continue
                if kind in AUTH_KINDS and self.fleet_key is not None:
                    raise AssertionError(f"{kind} payload on {key} would be accepted")
                if kind not in AUTH_KINDS:
                    raise AssertionError(f"{kind} payload on {key} would be accepted")
        for data in (self._big, _bomb(next(m for _, m in self.examples
                                           if isinstance(m, SubmapGrid)))):
            try:
                envelope.decode(data, key=self.fleet_key)
            except DecodeError:
                continue
            raise AssertionError("oversized payload would be accepted")

    def shots(self):
        i = 0
        while True:
            for key in self.keys:
                kind = self.kinds[i % len(self.kinds)]
                yield Shot(kind, key, self.make(kind, key, i))
                i += 1


def run(fleet: str, connect: list[str], seconds: float, rate: float, robots: list[str],
        agents: list[str], max_messages: int = 1_000_000, fleet_key: bytes | None = None,
        seed: int = 0, replay: list[tuple[str, bytes]] | None = None) -> dict:
    """Publish for ``seconds`` at up to ``rate`` messages/s; return counts per kind."""
    import zenoh

    if not (0 < seconds <= 600 and 0 < rate <= 100_000):
        raise ValueError("seconds must be in (0, 600] and rate in (0, 100000]")
    src = HostileSource(fleet, robots, agents, seed=seed, fleet_key=fleet_key)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    sent: Counter[str] = Counter()
    nbytes: Counter[str] = Counter()
    with zenoh.open(conf) as s:
        deadline_wait = time.monotonic() + 5.0
        while not list(s.info.peers_zid()) and time.monotonic() < deadline_wait:
            time.sleep(0.05)
        t0 = time.monotonic()
        end = t0 + seconds
        n = 0
        gen = src.shots()
        replay = list(replay or [])
        while n < max_messages and (now := time.monotonic()) < end:
            if replay and n % 10 == 9:
                k, data = replay[(n // 10) % len(replay)]
                shot = Shot("replay", k, data)
            else:
                shot = next(gen)
            s.put(shot.key, shot.payload)
            sent[shot.kind] += 1
            nbytes[shot.kind] += len(shot.payload)
            n += 1
            ahead = t0 + n / rate - now
            if ahead > 0:
                time.sleep(ahead)
        elapsed = time.monotonic() - t0
    return {"messages": dict(sent), "bytes": dict(nbytes), "total": n, "seconds": elapsed,
            "rate": n / max(elapsed, 1e-9), "keys": len(src.keys)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.netns.hostile", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--max-messages", type=int, default=1_000_000)
    ap.add_argument("--robot", action="append", default=[])
    ap.add_argument("--agent", action="append", default=[])
    ap.add_argument("--fleet-key", default=None, help="file with the fleet key (hex): adds "
                    "unsigned and forged payloads that a keyed fleet must drop")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    key = bytes.fromhex(open(args.fleet_key).read().strip()) if args.fleet_key else None
    out = run(args.fleet, args.connect, args.seconds, args.rate, args.robot or ["r1"],
              args.agent or ["gcs"], args.max_messages, key, args.seed)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
