"""Resync: agents compare digests and fetch what they lack, so nothing is lost to an outage.

Live pub/sub is best effort (a cut-off robot, a dropped sample, a late joiner). The store is the
source of truth, so after a (re)appearance and periodically each agent *pulls*:

1. it asks the peer for its compact digest (count + hash of ``key -> revision``) of everything
   it holds; equal to ours -> nothing to do (the steady state costs one small reply);
2. otherwise per bucket (``robots/<r>/``, ``master/lockdowns/<r>/``, ``operator/``) it compares
   compact digests, and for a bucket that differs asks for the full ``key -> revision`` map;
3. it fetches each item the peer holds that we lack, or hold at an older revision, with a Zenoh
   ``get`` on the item's own key: every agent answers such queries from its store (origin robot
   and GCS alike), the query names the holder the digest came from and the minimum revision;
4. each fetched payload goes to ``on_item(key, payload)`` - the runtime's receive path, which
   decodes, validates, stores and applies it exactly like a live sample (one path, one set of
   checks).

Cost: digests and fetches draw on this agent's send budget at GRID priority through
``Transport.reserve`` (an estimate before, the rest after the bytes arrive), so a catch-up never
starves lockdowns, constraints or poses, and the long-run rate stays within the budget. To keep
the periodic check cheap, a periodic round fetches a full bucket digest only for a mismatch that
has not changed since the previous round (so it is not just traffic in flight) and that it has
not already compared in full; every ``full_every``-th round and every (re)appearance compares
each differing bucket in full.

Digests follow ``protocol.messages.Digest`` over the same item kinds as the runtime's digest
queryable (submap metas and grids, constraints, lockdowns, operator constraints; not poses).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agent.transport import MessageClass, Transport
from protocol import envelope, keys
from protocol.errors import DecodeError
from protocol.messages import Digest, digest_hash

log = logging.getLogger(__name__)

#: what resync exchanges; robot poses are ephemeral and never fetched
ITEM_KINDS = frozenset({
    keys.Kind.SUBMAP_META, keys.Kind.SUBMAP_GRID, keys.Kind.CONSTRAINT, keys.Kind.LOCKDOWN,
    keys.Kind.OPERATOR_CONSTRAINT,
})

ItemCallback = Callable[[str, bytes], Any]


def is_item(key: str) -> bool:
    """Is ``key`` something resync exchanges (a concrete item key of the key-space)?"""
    try:
        return keys.parse(key).kind in ITEM_KINDS
    except keys.InvalidKey:
        return False


@dataclass(frozen=True)
class ResyncOptions:
    period_s: float = 20.0
    """Clock seconds between periodic rounds with every member."""
    full_every: int = 5
    """Every n-th periodic round compares every differing bucket in full."""
    timeout_s: float = 2.0
    """Wall seconds to wait for one digest or item reply."""
    concurrency: int = 4
    """Item fetches in flight at once."""
    fetch_estimate_bytes: int = 512
    """Budget reserved before each fetch; the rest is reserved once the reply's size is known."""
    digest_entry_bytes: int = 72
    """Estimated bytes per entry of a full digest (budget reserved before asking for one)."""
    retries: int = 5
    """Rounds retried when the peer does not answer (it may be just joining)."""
    retry_wall_s: float = 0.2
    """Wall seconds before the first retry (growing linearly)."""
    serve_digest: bool = False
    """Also answer ``agents/<id>/digest`` (when the runtime does not)."""


@dataclass
class ResyncStats:
    rounds: int = 0
    digests: int = 0
    full_digests: int = 0
    fetched: int = 0
    fetched_bytes: int = 0
    failed: int = 0
    """Items a peer listed but did not deliver (it left, or a fault cut the link)."""
    served: int = 0
    per_peer: dict[str, int] = field(default_factory=dict)


class _NoAnswer(TimeoutError):
    """The peer did not answer a digest query (it left, is cut off, or is still joining)."""


class Resync:
    """Digest comparison and pull-fetching for one agent (see the module docstring)."""

    def __init__(
        self,
        transport: Transport,
        store: Any,
        fleet: str,
        agent_id: str,
        clock: Any = None,
        on_item: ItemCallback | None = None,
        options: ResyncOptions | None = None,
        *,
        on_payload: ItemCallback | None = None,
    ) -> None:
        callback = on_item or on_payload
        if callback is None:
            raise ValueError("Resync needs on_item(key, payload): the runtime's receive path")
        self.transport = transport
        self.store = store
        self.fleet = fleet
        self.agent_id = agent_id
        self.clock = clock if clock is not None else transport.clock
        self.on_item = callback
        self.options = options or ResyncOptions()
        self.prefix = keys.fleet_prefix(fleet)
        self.stats = ResyncStats()
        self._tasks: list[asyncio.Task] = []
        self._peer_tasks: dict[str, asyncio.Task] = {}
        self._rerun: set[str] = set()
        self._last_seen: dict[tuple[str, str], str] = {}  # (peer, bucket) -> its hash last round
        self._checked: dict[tuple[str, str], str] = {}  # (peer, bucket) -> hash compared in full
        self._round_no = 0
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Serve items (and optionally digests), follow membership, start the periodic rounds."""
        t = self.transport
        f = self.fleet
        t.queryable(keys.submap_grid_all(f), self._serve_item, cls=MessageClass.GRID)
        t.queryable(keys.submap_meta_all(f), self._serve_item, cls=MessageClass.CONTROL)
        t.queryable(keys.constraint_all(f), self._serve_item, cls=MessageClass.CONTROL)
        t.queryable(keys.lockdown_all(f), self._serve_item, cls=MessageClass.CONTROL)
        t.queryable(keys.operator_constraint_all(f), self._serve_item, cls=MessageClass.CONTROL)
        if self.options.serve_digest:
            t.queryable(keys.agent_digest(f, self.agent_id), self.digest_handler,
                        cls=MessageClass.CONTROL)
        t.on_membership(self._on_membership)
        self._tasks.append(asyncio.get_running_loop().create_task(self._periodic(),
                                                                  name="resync-periodic"))

    async def close(self) -> None:
        self._closed = True
        tasks = self._tasks + list(self._peer_tasks.values())
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    # ------------------------------------------------------------------ serving
    def _own_entries(self, prefix: str) -> dict[str, int]:
        return {k: v for k, v in self.store.revisions(prefix).items() if is_item(k)}

    async def digest_handler(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer ``agents/<id>/digest[?prefix=...;compact=1]`` with a ``Digest`` envelope."""
        prefix = params.get("prefix", self.prefix)
        if not prefix.startswith(self.prefix):
            return []
        compact = params.get("compact", "") in ("1", "true")
        body = Digest.of(self.agent_id, self.clock.now(), self._own_entries(prefix),
                         prefix=prefix, compact=compact)
        data = envelope.encode(body, sender=self.agent_id, seq=self.store.next_seq(self.agent_id),
                               stamp=self.clock.now())
        return [(keys.agent_digest(self.fleet, self.agent_id), data)]

    async def _serve_item(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer a fetch of one concrete item key from the store (wildcards get nothing)."""
        holder = params.get("holder")
        if holder is not None and holder != self.agent_id:
            return []
        if not is_item(key):
            return []
        item = self.store.get(key)
        if item is None:
            return []
        try:
            min_rev = int(params.get("min_rev", "0"))
        except ValueError:
            return []
        if item.revision < min_rev:
            return []
        self.stats.served += 1
        return [(key, item.payload)]

    # ------------------------------------------------------------------ scheduling
    def _on_membership(self, agent: str, alive: bool) -> None:
        if alive and not self._closed:
            self.request(agent, full=True)

    def request(self, peer: str, full: bool = False) -> None:
        """Schedule a round with ``peer`` (coalesced with one already running)."""
        running = self._peer_tasks.get(peer)
        if running is not None and not running.done():
            self._rerun.add(peer)
            return
        task = asyncio.get_running_loop().create_task(self._round_task(peer, full),
                                                      name=f"resync-{peer}")
        self._peer_tasks[peer] = task

    async def _round_task(self, peer: str, full: bool) -> None:
        retries = 0
        while True:
            try:
                await self.sync_with(peer, full=full)
            except _NoAnswer:
                # A peer that just appeared may not have its queryables known to us yet.
                if retries < self.options.retries and peer in self.transport.members():
                    retries += 1
                    await asyncio.sleep(self.options.retry_wall_s * retries)
                    continue
            except asyncio.CancelledError:
                raise
            except Exception as err:  # one bad round must not stop resync
                log.warning("%s: resync with %s failed: %r", self.agent_id, peer, err)
            if peer not in self._rerun or self._closed:
                return
            self._rerun.discard(peer)
            full = True

    async def _periodic(self) -> None:
        while True:
            await self._sleep(self.options.period_s)
            self._round_no += 1
            full = self.options.full_every > 0 and self._round_no % self.options.full_every == 0
            for peer in sorted(self.transport.members()):
                self.request(peer, full=full)

    async def _sleep(self, dt: float) -> None:
        sleep = getattr(self.clock, "sleep", None)
        if sleep is not None:
            await sleep(dt)
        else:
            await asyncio.sleep(dt / float(getattr(self.clock, "scale", 1.0) or 1.0))

    # ------------------------------------------------------------------ one round
    async def sync_with(self, peer: str, full: bool = True) -> int:
        """Compare with ``peer`` and fetch what it has that we lack; returns items fetched.

        Raises ``TimeoutError`` when the peer does not answer its digest queries.
        """
        self.stats.rounds += 1
        top = await self._digest(peer, self.prefix, compact=True)
        if top is None:
            raise _NoAnswer(peer)
        own_top = self._own_entries(self.prefix)
        if top.hash == digest_hash(own_top):
            return 0
        wanted: dict[str, int] = {}
        buckets = self._buckets(peer, own_top)
        covered = 0
        for bucket in buckets:
            own = {k: v for k, v in own_top.items() if k.startswith(bucket)}
            compact = await self._digest(peer, bucket, compact=True)
            if compact is None:
                raise _NoAnswer(peer)
            covered += compact.count
            h = digest_hash(own)
            previous = self._last_seen.get((peer, bucket))
            self._last_seen[(peer, bucket)] = compact.hash
            if compact.hash == h or compact.count == 0:
                continue
            if not full and (
                previous != compact.hash  # still changing: probably traffic in flight
                or self._checked.get((peer, bucket)) == compact.hash  # compared already
            ):
                continue
            entries = await self._full_digest(peer, bucket, compact.count)
            if entries is not None:
                wanted.update(self._lacking(entries, own_top))
                self._checked[(peer, bucket)] = compact.hash
        if covered < top.count:  # items outside every bucket we know of (an unknown robot)
            entries = await self._full_digest(peer, self.prefix, top.count)
            if entries is not None:
                wanted.update(self._lacking(entries, own_top))
        if not wanted:
            return 0
        got = await self._fetch_all(peer, wanted)
        self.stats.per_peer[peer] = self.stats.per_peer.get(peer, 0) + got
        if got:
            log.info("%s: resync fetched %d/%d items from %s", self.agent_id, got, len(wanted),
                     peer)
        return got

    def _buckets(self, peer: str, own: dict[str, int]) -> list[str]:
        robots = {peer} | self.transport.members() | {self.agent_id}
        for key in own:
            try:
                p = keys.parse(key)
            except keys.InvalidKey:
                continue
            if p.robot is not None:
                robots.add(p.robot)
        out = []
        for r in sorted(robots):
            try:
                out.append(keys.robot_prefix(self.fleet, r))
                out.append(f"{self.prefix}master/lockdowns/{keys.check_name(r, 'robot')}/")
            except keys.InvalidKey:
                continue
        out.append(f"{self.prefix}operator/")
        return out

    @staticmethod
    def _lacking(theirs: dict[str, int], ours: dict[str, int]) -> dict[str, int]:
        return {k: r for k, r in theirs.items() if is_item(k) and ours.get(k, -1) < r}

    async def _digest(self, peer: str, prefix: str, compact: bool) -> Digest | None:
        cost = 256 if compact else 0
        if cost:
            await self.transport.reserve(cost, MessageClass.GRID)
        params = {"prefix": prefix}
        if compact:
            params["compact"] = "1"
        replies = await self.transport.get(keys.agent_digest(self.fleet, peer),
                                           self.options.timeout_s, params=params)
        self.stats.digests += 1
        for key, payload in replies:
            try:
                env = envelope.decode(payload, key_expr=key)
            except DecodeError as err:
                log.warning("%s: bad digest from %s: %s", self.agent_id, peer, err)
                continue
            body = env.body
            if isinstance(body, Digest) and body.agent == peer and body.prefix == prefix:
                return body
        return None

    async def _full_digest(self, peer: str, prefix: str, count: int) -> dict[str, int] | None:
        await self.transport.reserve(count * self.options.digest_entry_bytes, MessageClass.GRID)
        body = await self._digest(peer, prefix, compact=False)
        self.stats.full_digests += 1
        if body is None or body.entries is None:
            return None
        return dict(body.entries)

    async def _fetch_all(self, peer: str, wanted: dict[str, int]) -> int:
        # Metas and constraints before grids: a node (and its edges) is useful before its cells.
        order = sorted(wanted, key=lambda k: (k.endswith("/grid"), k))
        queue: asyncio.Queue[str] = asyncio.Queue()
        for k in order:
            queue.put_nowait(k)
        got = 0

        async def worker() -> None:
            nonlocal got
            while not queue.empty() and not self._closed:
                key = queue.get_nowait()
                if await self._fetch(peer, key, wanted[key]):
                    got += 1

        workers = [asyncio.ensure_future(worker()) for _ in range(self.options.concurrency)]
        try:
            await asyncio.gather(*workers)
        finally:
            for w in workers:
                w.cancel()
        return got

    async def _fetch(self, peer: str, key: str, revision: int) -> bool:
        est = self.options.fetch_estimate_bytes
        cls = MessageClass.GRID
        await self.transport.reserve(est, cls)
        replies = await self.transport.get(
            key, self.options.timeout_s, params={"holder": peer, "min_rev": str(revision)}
        )
        for rkey, payload in replies:
            if rkey != key:
                continue
            extra = len(rkey) + len(payload) - est
            if extra > 0:
                await self.transport.reserve(extra, cls)
            self.stats.fetched += 1
            self.stats.fetched_bytes += len(payload)
            result = self.on_item(rkey, payload)
            if asyncio.iscoroutine(result):
                await result
            return True
        self.stats.failed += 1
        return False
