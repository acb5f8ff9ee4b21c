"""Resync: agents compare digests and fetch what they lack, so nothing is lost to an outage.

The store is the source of truth and live pub/sub best effort, so after a (re)appearance and
periodically (``period_s``, one member in turn) each agent *pulls*: it compares the peer's
compact digest with its own, then per bucket (``robots/<r>/``, ``master/lockdowns/<r>/``,
``operator/``) the summaries and, where they differ, the full ``key -> revision`` maps, and
fetches what it lacks with budgeted ``get`` queries every holder answers from its store. Each
fetched payload goes to ``on_item(key, payload)``, the runtime's receive path (one path, one
set of checks). This module runs the rounds and serves digests and items; what to ask is
``resync_plan``, asking is ``resync_fetch``. The whole algorithm, its costs and the rules for
a returning peer: docs/transport.md, "Resync".
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agent.transport.budget import MessageClass
from agent.transport.resync_fetch import Fetcher
from agent.transport.resync_plan import (
    bucket_of,
    buckets_for,
    is_bucket,
    is_item,
    lacking,
    parse_item_request,
)
from agent.transport.session import Transport
from protocol import envelope, keys
from protocol.digest import Digest, bucket_hash, digest_hash

log = logging.getLogger(__name__)

ItemCallback = Callable[[str, bytes], Any]
MAX_KEYS_CACHED = 1_000_000
"""Keys whose bucket is remembered (a bound: the memo is rebuilt when it is full)."""
MAX_PREFIXES_CACHED = 64



@dataclass(frozen=True)
class ResyncOptions:
    period_s: float = 15.0
    """Clock seconds between periodic rounds (each with the next member in turn)."""
    full_every: int = 4
    """Every n-th periodic round compares every differing bucket in full."""
    timeout_s: float = 10.0
    """Wall seconds to wait for a digest (the peer's reply waits for its budget)."""
    fetch_timeout_s: float = 30.0
    """Wall seconds to wait for one batch of items."""
    batch: int = 8
    """Items asked for in one query (its replies must arrive within ``fetch_timeout_s`` even
    when the answering agent's budget paces them: 8 grids of a few kB at 10 kbit/s is ~20 s)."""
    max_items_per_query: int = 256
    """Most items this agent answers in one query (a bigger ask is truncated, not refused)."""
    confirm_s: float = 2.0
    """Clock seconds between finding items lacking and fetching those still lacking then."""
    settle_s: float = 5.0
    """Clock seconds a (re)appeared peer's own bucket must stay unchanged (on both sides)
    before it is compared: the peer may still be sending what it held while cut off."""
    settle_max_s: float = 60.0
    """Compare it anyway after this long."""
    retries: int = 5
    """Rounds retried when the peer does not answer (it may be just joining)."""
    retry_wall_s: float = 0.2
    """Wall seconds before the first retry (growing linearly)."""
    fetch_retries: int = 3
    """Times items a peer listed but did not deliver are asked for again within the round,
    after ``fetch_backoff_s`` wall seconds, doubling up to ``fetch_backoff_max_s`` (a reply
    lost to a loaded link is fetched again in seconds, not at a later periodic round)."""
    fetch_backoff_s: float = 0.5
    fetch_backoff_max_s: float = 4.0
    inflight: int = 2
    """Batch queries outstanding per holder at once."""
    stripe: bool = True
    """A fetch of more than one batch is spread over every reachable agent: batches go to the
    peer that listed the items and to the others in turn, in parallel, each answering from its
    own store within its own budget (what a helper lacks is then asked of the peer). A robot
    back from a dropout thus catches up at the fleet's combined uplink, not one robot's."""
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
    """Items a peer listed but did not deliver, even when asked again (it left, or a fault
    cut the link)."""
    retried: int = 0
    """Items asked for again within a round (of a helper from the peer, or after a backoff)."""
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
        signer: Callable[[bytes], bytes] | None = None,
        open_digest: Callable[[bytes, str], Any] | None = None,
    ) -> None:
        """``signer``: signs this agent's digest replies (``agent.security.signing.Signer``);
        ``open_digest(payload, key)``: verifies a peer's digest reply against the roster
        (``AgentSecurity.decode_resync``); without them digests are neither signed nor
        checked (an insecure fleet)."""
        callback = on_item or on_payload
        if callback is None:
            raise ValueError("Resync needs on_item(key, payload): the runtime's receive path")
        self.transport = transport
        self.store = store
        self.fleet = fleet
        self.agent_id = agent_id
        self.clock = clock if clock is not None else transport.clock
        self.on_item = callback
        self.signer = signer
        self.options = options or ResyncOptions()
        self.prefix = keys.fleet_prefix(fleet)
        self.stats = ResyncStats()
        self._tasks: list[asyncio.Task] = []
        self._peer_tasks: dict[str, asyncio.Task] = {}
        # peer -> (full, joined, owner_first) asked for while a round with it was running
        self._rerun: dict[str, tuple[bool, bool, bool]] = {}
        self._last_seen: dict[str, str] = {}  # bucket -> the short hash seen of it last round
        self._checked: dict[tuple[str, str], str] = {}  # (peer, bucket) -> hash compared in full
        self._round_no = 0
        self._turn_offset = zlib.crc32(agent_id.encode())
        self._closed = False
        self._bucket_locks: dict[str, asyncio.Lock] = {}
        self._buckets: dict[str, str | None] = {}  # key -> its bucket (None: not an item)
        self._cache: dict[str, tuple[int, Any]] = {}  # prefix -> (store.changes, _derived)
        self._fetch = Fetcher(transport, store, fleet, agent_id, self.options, self.stats,
                              callback, lambda: self._closed, open_digest)

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Serve items (and optionally digests), follow membership, start the periodic rounds."""
        t = self.transport
        f = self.fleet
        # Catch-up replies are GRID class: they wait behind live lockdowns, constraints, poses.
        for expr in (f"{self.prefix}robots/*/**", f"{self.prefix}master/lockdowns/**",
                     keys.operator_constraint_all(f), keys.operator_switch_all(f)):
            t.queryable(expr, self._serve_items, cls=MessageClass.GRID, budgeted=True)
        if self.options.serve_digest:
            t.queryable(keys.agent_digest(f, self.agent_id), self.digest_handler,
                        cls=MessageClass.GRID, budgeted=True)
        t.on_membership(self._on_membership)
        self._tasks.append(asyncio.get_running_loop().create_task(self._periodic(),
                                                                  name="resync-periodic"))

    async def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Wait (wall seconds) until no round or deferred comparison is running; False if not."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline:
            busy = [t for t in self._peer_tasks.values() if not t.done()]
            busy += [t for t in self._tasks if not t.done() and t.get_name() != "resync-periodic"]
            if not busy:
                return True
            await asyncio.sleep(0.02)
        return False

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
        """``key -> revision`` of the items held under ``prefix`` (read-only: it is cached)."""
        return self._derived(prefix)[0]

    def _derived(self, prefix: str) -> tuple[dict[str, int], str, dict[str, dict[str, int]]]:
        """The held items under ``prefix``, their digest hash and their bucket grouping,
        computed once per change of the store: every peer's round and every digest query
        asks for them, and parsing each key each time was most of a loaded agent's CPU."""
        changes = getattr(self.store, "changes", None)
        hit = self._cache.get(prefix)
        if hit is not None and changes is not None and hit[0] == changes:
            return hit[1]
        revs = self.store.revisions(prefix)
        for k in revs.keys() - self._buckets.keys():
            if len(self._buckets) >= MAX_KEYS_CACHED:
                self._buckets.clear()
            self._buckets[k] = bucket_of(k, self.prefix) if is_item(k) else None
        buckets = self._buckets
        entries = {k: v for k, v in revs.items() if buckets.get(k, "") is not None}
        grouped: dict[str, dict[str, int]] = {}
        for k, r in entries.items():
            b = buckets.get(k) or bucket_of(k, self.prefix)
            if b.startswith(prefix):
                grouped.setdefault(b[len(prefix):], {})[k] = r
        out = (entries, digest_hash(entries), grouped)
        if changes is not None:
            if len(self._cache) >= MAX_PREFIXES_CACHED:
                self._cache.clear()
            self._cache[prefix] = (changes, out)
        return out

    async def digest_handler(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer ``agents/<id>/digest[?prefix=...;compact=1]`` with a ``Digest`` envelope."""
        prefix = params.get("prefix", self.prefix)
        if not prefix.startswith(self.prefix):
            return []
        compact = params.get("compact", "") in ("1", "true")
        entries, entries_hash, grouped = self._derived(prefix)
        if compact and params.get("buckets", "") in ("1", "true") and (
            params.get("have") != entries_hash  # (equal: the asker needs no more)
        ):
            body = Digest.summary(self.agent_id, self.clock.now(), grouped, prefix=prefix)
        elif not compact and params.get("packed", "") in ("1", "true"):
            body = Digest.packed_of(self.agent_id, self.clock.now(), entries, prefix=prefix)
        else:
            body = Digest.of(self.agent_id, self.clock.now(), entries, prefix=prefix,
                             compact=compact)
        data = envelope.encode(body, sender=self.agent_id, seq=self.store.next_seq(self.agent_id),
                               signer=self.signer,
                               stamp=self.clock.now())
        return [(keys.agent_digest(self.fleet, self.agent_id), data)]

    async def _serve_items(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """Answer a fetch from the store: a batch (``<prefix>**?items=...``) or one item key.

        A wildcard without ``items`` gets nothing: no agent dumps its store on a pattern.
        """
        holder = params.get("holder")
        if holder is not None and holder != self.agent_id:
            return []
        try:
            wanted = parse_item_request(key, params, self.prefix,
                                        self.options.max_items_per_query)
        except ValueError:
            return []  # a garbled request: nothing to give
        out = []
        for k, min_rev in wanted:
            if not is_item(k):
                continue
            item = self.store.get(k)
            if item is not None and item.revision >= min_rev:
                out.append((k, item.payload))
        self.stats.served += len(out)
        return out

    # ------------------------------------------------------------------ scheduling
    def _on_membership(self, agent: str, alive: bool) -> None:
        if alive and not self._closed:
            # Who is coming back? If we were alone, it is us: every peer's own bucket holds
            # what we missed, best fetched from that peer (all of them at once). Otherwise it
            # is the peer, which is still sending what it held: compare its bucket once settled.
            we_returned = bool(getattr(self.transport, "was_alone", False))
            self.request(agent, full=True, joined=not we_returned, owner_first=we_returned)

    def request(
        self, peer: str, full: bool = False, joined: bool = False, owner_first: bool = False
    ) -> None:
        """Schedule a round with ``peer`` (coalesced with one already running)."""
        running = self._peer_tasks.get(peer)
        if running is not None and not running.done():
            old = self._rerun.get(peer, (False, False, False))
            self._rerun[peer] = (full or old[0], joined or old[1], owner_first or old[2])
            return
        task = asyncio.get_running_loop().create_task(
            self._round_task(peer, (full, joined, owner_first)), name=f"resync-{peer}"
        )
        self._peer_tasks[peer] = task

    async def _round_task(self, peer: str, mode: tuple[bool, bool, bool]) -> None:
        retries = 0
        while True:
            full, joined, owner_first = mode
            try:
                await self.sync_with(peer, full=full, defer_own=joined, owner_first=owner_first)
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
            mode = self._rerun.pop(peer)
            retries = 0

    async def _periodic(self) -> None:
        # One peer per tick, in turn: every agent is asked about as often as it asks, and the
        # steady-state cost stays one compact digest per period whatever the fleet's size.
        while True:
            await self._sleep(self.options.period_s)
            members = sorted(self.transport.members())
            if not members:
                continue
            self._round_no += 1
            full = self.options.full_every > 0 and self._round_no % self.options.full_every == 0
            # Each agent starts its turn at a different member (by a hash of its id): in step,
            # every agent would ask the same peer at once, and that peer's whole budget would go
            # to digest replies while its own grids wait.
            turn = (self._round_no + self._turn_offset) % len(members)
            self.request(members[turn], full=full)

    async def _sleep(self, dt: float) -> None:
        sleep = getattr(self.clock, "sleep", None)
        if sleep is not None:
            await sleep(dt)
        else:
            await asyncio.sleep(dt / float(getattr(self.clock, "scale", 1.0) or 1.0))

    # ------------------------------------------------------------------ one round
    async def sync_with(
        self,
        peer: str,
        full: bool = True,
        only: list[str] | None = None,
        defer_own: bool = False,
        owner_first: bool = False,
    ) -> int:
        """Compare with ``peer`` and fetch what it has that we lack; returns items fetched.

        ``only``: compare just these buckets (no top-level check). ``defer_own``: leave the
        peer's own bucket to :meth:`_settle_own`, which waits until it stops changing (a peer
        back from a dropout is still sending its held messages; fetching them as well would
        pay for them twice). ``owner_first``: skip other robots' buckets whose robot is a
        member too (our round with it fetches them, from its own uplink, at the same time).
        Fetches of one bucket run one peer at a time and ask only for what is still lacking,
        so what one peer delivered is not asked of the next. Raises ``TimeoutError`` when the
        peer does not answer.
        """
        return await self._sync(peer, full, only, defer_own, owner_first)

    async def _sync(
        self, peer: str, full: bool, only: list[str] | None, defer_own: bool,
        owner_first: bool = False,
    ) -> int:
        self.stats.rounds += 1
        own_top, own_hash, _ = self._derived(self.prefix)
        top = None
        summary: dict[str, tuple[int, str]] | None = None  # bucket -> (count, short hash)
        if only is None:
            # One query: the peer's compact digest and, where it differs from ours, its
            # per-bucket summary (a peer that does not know summaries sends the compact form).
            top = await self._fetch.digest(peer, self.prefix, compact=True, summary=True,
                                     have=own_hash)
            if top is None:
                raise _NoAnswer(peer)
            if top.hash == own_hash:
                return 0
            if top.buckets is not None:
                summary = {self.prefix + b: v for b, v in top.buckets.items()
                           if is_bucket(self.prefix + b, self.prefix)}
        wanted: dict[str, dict[str, int]] = {}  # bucket -> key -> revision
        if summary is not None:  # every bucket the peer holds anything in, and only those
            buckets = sorted(summary)
        else:
            buckets = only if only is not None else buckets_for(
                self.fleet, self.agent_id, peer, self.transport.members(), own_top)
        own_bucket = keys.robot_prefix(self.fleet, peer)
        deferred = defer_own and own_bucket in buckets
        if deferred:  # not compared now: and so no "unknown robot" fallback this round
            self._spawn(self._settle_own(peer), f"resync-settle-{peer}")
            buckets = [b for b in buckets if b != own_bucket]
        if owner_first:
            others = self.transport.members() - {peer, self.agent_id}
            skip = {keys.robot_prefix(self.fleet, r) for r in others}
            deferred = deferred or any(b in skip for b in buckets)
            buckets = [b for b in buckets if b not in skip]
        if summary is not None:
            compacts = [summary[b] for b in buckets]
        else:
            # (a peer without summaries: one compact query per bucket, all at once, so a
            # round is as slow as its slowest answer rather than the sum of them)
            replies = await asyncio.gather(
                *(self._fetch.digest(peer, b, compact=True) for b in buckets)
            )
            if any(c is None for c in replies):
                raise _NoAnswer(peer)
            compacts = [(c.count, c.hash[:16]) for c in replies]
        covered = sum(c for c, _ in compacts)
        to_compare = []
        for bucket, (count, h) in zip(buckets, compacts, strict=True):
            own = {k: v for k, v in own_top.items() if k.startswith(bucket)}
            # What was seen of this bucket in the previous round, from whichever peer: up-to-date
            # peers hold the same copy, so a difference that persists from one round to the next
            # is not just traffic in flight. (Keyed by peer, a fleet of N agents would meet each
            # peer once every N periods, and a periodic round would never compare anything.)
            previous = self._last_seen.get(bucket)
            self._last_seen[bucket] = h
            if h == bucket_hash(own) or count == 0:
                continue
            if not full and (
                previous != h  # still changing: probably traffic in flight
                or self._checked.get((peer, bucket)) == h  # compared already
            ):
                continue
            if defer_own and count <= len(own):
                # The peer is the one coming back: what it holds of other robots is most
                # likely a subset of ours (it missed things), and its full digest of each
                # such bucket would take its uplink just when its own outage work must go
                # out. Compared by the next full periodic round instead.
                continue
            to_compare.append((bucket, h))
        fulls = await asyncio.gather(*(self._fetch.full_digest(peer, b) for b, _ in to_compare))
        for (bucket, h), entries in zip(to_compare, fulls, strict=True):
            if entries is not None:
                wanted[bucket] = lacking(entries, own_top)
                self._checked[(peer, bucket)] = h
        if top is not None and not deferred and covered < top.count:  # outside every bucket
            entries = await self._fetch.full_digest(peer, self.prefix)
            if entries is not None:
                known = {k for b in wanted.values() for k in b}
                for k, r in lacking(entries, own_top).items():
                    if k not in known:
                        wanted.setdefault(bucket_of(k, self.prefix), {})[k] = r
        if wanted and self.options.confirm_s > 0 and not owner_first:
            # (not when this agent is the one back: what it missed was sent while it was away
            # and is not on its way any more)
            # Much of what a digest shows us lacking is on its way live (the peer stores an
            # item before its budget lets it go): give it a moment, then ask only for the rest.
            await self._sleep(self.options.confirm_s)
        wanted = {b: self._fetch.still_lacking(items) for b, items in wanted.items()}
        total = sum(len(w) for w in wanted.values())
        if not total:
            return 0
        got = asked = 0
        for bucket, items in wanted.items():
            # One peer at a time per bucket: what one delivered, the next is not asked for.
            async with self._bucket_locks.setdefault(bucket, asyncio.Lock()):
                g, a = await self._fetch.fetch_bucket(peer, bucket, items)
            got, asked = got + g, asked + a
            if self._fetch.still_lacking(items):
                # Not all delivered: the bucket is not "compared already", or a later
                # periodic round would skip it for as long as the peer's copy stays the same.
                self._checked.pop((peer, bucket), None)
        if asked:
            log.info("%s: resync fetched %d/%d items from %s", self.agent_id, got, asked, peer)
        return got

    async def _settle_own(self, peer: str) -> None:
        """Compare ``peer``'s own bucket once neither side's copy has changed for a while."""
        bucket = keys.robot_prefix(self.fleet, peer)
        deadline = self.clock.now() + self.options.settle_max_s
        previous = None
        try:
            while True:
                compact = await self._fetch.digest(peer, bucket, compact=True)
                if compact is None:
                    return
                own = self._derived(bucket)[1]
                if compact.hash == own:
                    return
                state = (compact.hash, own)
                if state == previous or self.clock.now() >= deadline:
                    break
                previous = state
                await self._sleep(self.options.settle_s)
            await self.sync_with(peer, full=True, only=[bucket])
        except Exception as err:  # the next periodic round will try again
            log.warning("%s: settling %s's bucket failed: %r", self.agent_id, peer, err)

    def _spawn(self, coro, name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.append(task)

        def forget(t: asyncio.Task) -> None:
            if t in self._tasks:
                self._tasks.remove(t)

        task.add_done_callback(forget)

