"""Resync's fetching: digest queries to a peer, and item fetches striped over the reachable
holders within each one's budget, retried with a bounded backoff (docs/transport.md,
"Resync"). What to ask is planned by ``resync_plan``; rounds run in ``resync``.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from agent.transport.resync_plan import fetch_batches
from protocol import envelope, keys
from protocol.digest import Digest
from protocol.errors import DecodeError

if TYPE_CHECKING:
    from agent.transport.resync import ResyncOptions, ResyncStats
    from agent.transport.session import Transport

log = logging.getLogger("agent.transport.resync")


class Fetcher:
    """Asks peers for digests and items on behalf of one agent's :class:`Resync`."""

    def __init__(self, transport: Transport, store: Any, fleet: str, agent_id: str,
                 options: ResyncOptions, stats: ResyncStats,
                 on_item: Callable[[str, bytes], Any], closed: Callable[[], bool],
                 open_digest: Callable[[bytes, str], Any] | None = None) -> None:
        self.transport = transport
        self.store = store
        self.fleet = fleet
        self.agent_id = agent_id
        self.options = options
        self.stats = stats
        self.on_item = on_item
        self.closed = closed
        # a peer's digest reply, verified against the roster in a secured fleet
        self.open_digest = open_digest or (lambda data, key: envelope.decode(data, key_expr=key))

    def still_lacking(self, items: dict[str, int]) -> dict[str, int]:
        """Those of ``items`` the store still lacks at the wanted revision (live traffic and
        earlier fetches may have brought them since the digests were compared)."""
        out = {}
        for k, r in items.items():
            held = self.store.revision(k)
            if held is None or held < r:
                out[k] = r
        return out

    async def digest(self, peer: str, prefix: str, compact: bool, summary: bool = False,
                      have: str | None = None) -> Digest | None:
        params = {"prefix": prefix}
        if compact:
            params["compact"] = "1"
        else:
            params["packed"] = "1"  # (a peer that does not pack lists the entries instead)
        if summary:
            params["buckets"] = "1"
            if have is not None:
                params["have"] = have
        replies = await self.transport.get(keys.agent_digest(self.fleet, peer),
                                           self.options.timeout_s, params=params)
        self.stats.digests += 1
        for key, payload in replies:
            try:
                env = self.open_digest(payload, key)
            except DecodeError as err:
                log.warning("%s: bad digest from %s: %s", self.agent_id, peer, err)
                continue
            body = env.body
            if isinstance(body, Digest) and body.agent == peer and body.prefix == prefix:
                return body
        return None

    async def full_digest(self, peer: str, prefix: str) -> dict[str, int] | None:
        body = await self.digest(peer, prefix, compact=False)
        self.stats.full_digests += 1
        return None if body is None else body.all_entries()

    async def fetch_bucket(
        self, peer: str, bucket: str, items: dict[str, int]
    ) -> tuple[int, int]:
        """Fetch ``items`` (all under ``bucket``) that ``peer`` listed, skipping those that
        arrived meanwhile; returns (fetched, asked for).

        Batches of ``batch`` items; more than one batch's worth is striped over the reachable
        agents (``stripe``): batches (small items many to a query, grids two) go into one
        queue that every holder draws from, ``inflight`` at a time, each paced by its own
        budget, so an agent with spare uplink (the GCS, say) takes more of them than a robot
        busy with its own grids. What a helper did not deliver goes back to ``peer``; what
        ``peer`` did not deliver is asked again after a bounded backoff (``fetch_retries``),
        as long as it is still a member.
        """
        n = self.options.batch
        holders = [peer]
        striped = self.options.stripe and len(items) > n
        if striped:
            holders += sorted(self.transport.members() - {peer, self.agent_id})
        queue: deque[list[str]] = deque(fetch_batches(items, n, striped))
        results = await asyncio.gather(
            *(self._fetch_share(h, bucket, queue, items) for h in holders)
        )
        got = sum(r[0] for r in results)
        asked = sum(r[1] for r in results)
        left = [k for r in results for k in r[2]]
        backoff = self.options.fetch_backoff_s
        attempt = 0
        while left and not self.closed():
            # Helpers' leftovers go to the peer at once; the peer's own after a backoff.
            if attempt >= self.options.fetch_retries or peer not in self.transport.members():
                break
            if attempt > 0 or all(r[3] == peer for r in results if r[2]):
                await asyncio.sleep(backoff)
                backoff = min(2.0 * backoff, self.options.fetch_backoff_max_s)
            attempt += 1
            retry = deque(left[i : i + n] for i in range(0, len(left), n))
            g, a, left, _ = await self._fetch_share(peer, bucket, retry, items)
            got, asked = got + g, asked + a
            self.stats.retried += a
        self.stats.failed += len(self.still_lacking({k: items[k] for k in left}))
        return got, asked

    async def _fetch_share(
        self, holder: str, bucket: str, batches: deque, items: dict[str, int]
    ) -> tuple[int, int, list[str], str]:
        """Ask ``holder`` for batches drawn from ``batches`` (shared with other holders),
        ``inflight`` at a time (the next query already waits in the holder's send queue while
        it sends the replies to the previous one, so its uplink never idles for a round trip);
        returns (fetched, asked, still lacking, holder)."""
        got = asked = 0
        left: list[str] = []

        async def one() -> None:
            nonlocal got, asked
            while batches and not self.closed():
                batch = batches.popleft()
                chunk = list(self.still_lacking({k: items[k] for k in batch}))
                if not chunk:
                    continue
                asked += len(chunk)
                ask = ",".join(f"{k[len(bucket):]}+{items[k]}" for k in chunk)
                replies = await self.transport.get(
                    bucket + "**", self.options.fetch_timeout_s,
                    params={"holder": holder, "items": ask},
                )
                wanted = set(chunk)
                for rkey, payload in replies:
                    if rkey not in wanted:
                        continue
                    wanted.discard(rkey)
                    got += 1
                    self.stats.fetched += 1
                    self.stats.fetched_bytes += len(payload)
                    self.stats.per_peer[holder] = self.stats.per_peer.get(holder, 0) + 1
                    result = self.on_item(rkey, payload)
                    if asyncio.iscoroutine(result):
                        await result
                left.extend(k for k in chunk if k in wanted)

        await asyncio.gather(*(one() for _ in range(max(1, self.options.inflight))))
        return got, asked, self._lacking_keys(left, items), holder

    def _lacking_keys(self, keys_: list[str], items: dict[str, int]) -> list[str]:
        still = self.still_lacking({k: items[k] for k in keys_})
        return [k for k in keys_ if k in still]


