"""Resync's planning, pure: which buckets to compare, what is lacking, how to batch a fetch,
and how to read an item request. No I/O; ``agent/transport/resync.py`` runs the rounds and
``resync_fetch.py`` asks the peers (docs/transport.md, "Resync").
"""

from __future__ import annotations

from protocol import keys
from protocol.registry import is_resync_item

#: is a key something resync exchanges? (the registry's ``resync`` column)
is_item = is_resync_item


def buckets_for(fleet: str, agent_id: str, peer: str, members: set[str],
                own: dict[str, int]) -> list[str]:
    """Every bucket to compare with ``peer``: each robot's (known from members and from the
    keys held), each robot's lockdowns, and the operator's."""
    prefix = keys.fleet_prefix(fleet)
    robots = {peer} | members | {agent_id}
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
            out.append(keys.robot_prefix(fleet, r))
            out.append(f"{prefix}master/lockdowns/{keys.check_name(r, 'robot')}/")
        except keys.InvalidKey:
            continue
    out.append(f"{prefix}operator/")
    return out


def lacking(theirs: dict[str, int], ours: dict[str, int]) -> dict[str, int]:
    """Items of ``theirs`` we lack or hold at an older revision."""
    return {k: r for k, r in theirs.items() if is_item(k) and ours.get(k, -1) < r}


def fetch_batches(items: dict[str, int], batch: int, stripe: bool) -> list[list[str]]:
    """The queries a fetch of ``items`` asks, in order: metas and constraints before grids (a
    node and its edges are useful before its cells). Striped (more than one batch's worth,
    spread over several holders) the small items go two batches' worth per query and the grids
    (kilobytes each) two per query, so the bytes spread evenly over the holders while the
    queries - which the asking agent sends, and pays for - stay few."""
    order = sorted(items, key=lambda k: (k.endswith("/grid"), k))
    n = batch
    if stripe:
        small = [k for k in order if not k.endswith("/grid")]
        grids = [k for k in order if k.endswith("/grid")]
        return ([small[i : i + 2 * n] for i in range(0, len(small), 2 * n)]
                + [grids[i : i + 2] for i in range(0, len(grids), 2)])
    return [order[i : i + n] for i in range(0, len(order), n)]


def parse_item_request(key: str, params: dict[str, str], prefix: str,
                       max_items: int) -> list[tuple[str, int]]:
    """``(key, min revision)`` asked by a fetch: a batch (``<prefix>**?items=<rel>+<rev>,...``,
    at most ``max_items``) or one item key (``?min_rev=``). A wildcard without ``items`` asks
    for nothing (no agent dumps its store on a pattern); ``ValueError`` when garbled."""
    wanted: list[tuple[str, int]] = []
    if "items" in params:
        if not key.endswith("/**") or not key.startswith(prefix):
            return []
        base = key[:-2]
        for entry in params["items"].split(",")[:max_items]:
            rel, _, rev = entry.rpartition("+")
            wanted.append((base + rel, int(rev)))
    else:
        wanted.append((key, int(params.get("min_rev", "0"))))
    return wanted


def is_bucket(bucket: str, prefix: str) -> bool:
    """Is ``bucket`` one of the bucket prefixes :func:`bucket_of` makes? (A peer's summary
    names buckets; anything else in it is ignored rather than queried.)"""
    rest = bucket[len(prefix):] if bucket.startswith(prefix) else None
    if rest is None or not rest.endswith("/"):
        return False
    parts = rest[:-1].split("/")
    try:
        if parts[:1] == ["robots"] and len(parts) == 2:
            keys.check_name(parts[1], "robot")
        elif parts[:2] == ["master", "lockdowns"] and len(parts) == 3:
            keys.check_name(parts[2], "robot")
        elif parts != ["operator"]:
            return False
    except keys.InvalidKey:
        return False
    return True


def bucket_of(key: str, prefix: str) -> str:
    """The resync bucket (a string prefix ending in '/') an item key falls in."""
    p = keys.parse(key)
    if p.kind is keys.Kind.LOCKDOWN:
        return f"{prefix}master/lockdowns/{p.robot}/"
    if p.kind in (keys.Kind.OPERATOR_CONSTRAINT, keys.Kind.OPERATOR_SWITCH):
        return f"{prefix}operator/"
    return f"{prefix}robots/{p.robot}/"
