"""The agent's view of its store (``agent.store.Store``): the few operations the runtime needs.

Kept in one place so that the runtime's persistence-first discipline reads clearly (put before
publish, replay on start, next sequence number from the store) and so that a change in the
store's API touches one module.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path


def open_store(path: Path):
    from agent.store import Store

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return Store(path)


def put(store, key: str, data: bytes, revision: int) -> bool:
    """Write ``data`` under ``key`` if it is newer than what is held; True when it was."""
    return bool(store.put(key, revision, data))


def items(store, prefix: str) -> Iterator[tuple[str, bytes]]:
    """Every ``(key, payload)`` held under ``prefix``."""
    for rec in store.items(prefix):
        yield rec.key, rec.payload


def next_seq(store, sender: str) -> int:
    """The next envelope sequence number of ``sender``, persisted so a restart continues it."""
    return int(store.next_seq(sender))


def close(store) -> None:
    if store is not None:
        store.close()
