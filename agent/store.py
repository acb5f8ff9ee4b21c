"""The agent's store: everything it produced or received, keyed by Zenoh key, newest revision.

One SQLite file per agent, in WAL mode. The runtime writes an item here *before* it publishes
or applies it, so a crash (even SIGKILL) loses nothing that :meth:`Store.put` returned for, and
a restarted agent resumes from what it holds. Writes are idempotent: an item is replaced only by
a strictly higher revision, so receiving the same message twice, or an old one late, is a
no-op. :meth:`Store.digest` summarises what the store holds so that two agents can see cheaply
whether they differ (resync), and :meth:`Store.next_seq` hands out per-sender envelope sequence
numbers that keep increasing across restarts (receivers' replay guards depend on that).

Threading: a ``Store`` belongs to the thread that opened it (the agent's asyncio thread); a
call from any other thread raises ``sqlite3.ProgrammingError``. Each call is short (one indexed
statement), which is why it is fine to call from the event loop. One process per file: opening
a store that another live process holds raises :class:`StoreError` (two agents with one name
would otherwise hand out the same sequence numbers).

Durability: with ``synchronous="NORMAL"`` (default) an acknowledged item survives any crash of
the process (SIGKILL included: WAL frames reach the OS before ``put`` returns); after a power
loss the file is consistent but may lack the last moments, which resync brings back from the
agents that received them. ``"FULL"`` fsyncs every commit, so items also survive power loss,
at milliseconds per ``put`` (docs/BENCHMARKS.md, "choices"), too slow for an event loop
that stores every received message of a fleet. Sequence numbers are
power-loss safe in both modes: :meth:`Store.next_seq` reserves them in blocks with a synced
write, so a number once handed out is never handed out again.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sqlite3
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

from protocol import keys
from protocol.digest import digest_hash

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_REVISION = 2**63 - 1
SEQ_BLOCK = 1024  # sequence numbers reserved per synced write (a restart skips the unused rest)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    key       TEXT PRIMARY KEY,
    revision  INTEGER NOT NULL,
    payload   BLOB NOT NULL,
    stored_at REAL NOT NULL
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS counters (
    name  TEXT PRIMARY KEY,
    value INTEGER NOT NULL
) WITHOUT ROWID;
"""

_UPSERT = """
INSERT INTO items (key, revision, payload, stored_at) VALUES (?, ?, ?, ?)
ON CONFLICT (key) DO UPDATE SET
    revision = excluded.revision, payload = excluded.payload, stored_at = excluded.stored_at
WHERE excluded.revision > items.revision
"""


class StoreError(Exception):
    """The store cannot be opened or written as asked; the message names the file and why."""


class StoredItem(NamedTuple):
    """One held item. (Field order: key, payload, revision, stored_at.)"""

    key: str
    payload: bytes
    revision: int
    stored_at: float  # wall-clock seconds when this revision was written (diagnostics only)


class StoreDigest(NamedTuple):
    """What a store holds under a prefix: ``key -> revision``, and the hash of that map
    (``protocol.messages.digest_hash``, the same one a :class:`~protocol.messages.Digest`
    carries)."""

    entries: dict[str, int]
    hash: str

    @property
    def count(self) -> int:
        return len(self.entries)


def _cmdline() -> str:
    try:
        raw = Path(f"/proc/{os.getpid()}/cmdline").read_bytes()[:400]
    except OSError:
        return "?"
    return " ".join(p.decode(errors="replace") for p in raw.split(b"\0") if p)


def _prefix_range(prefix: str) -> tuple[str, str | None]:
    """``[low, high)`` such that exactly the strings starting with ``prefix`` fall inside, so a
    prefix listing is an index range scan (no LIKE, so no escaping of ``_`` and ``%``)."""
    if not prefix:
        return "", None
    return prefix, prefix[:-1] + chr(ord(prefix[-1]) + 1)


class Store:
    """An agent's persistent item store; see the module docstring for the guarantees."""

    def __init__(self, path: str | os.PathLike[str], *, synchronous: str = "NORMAL") -> None:
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be 'FULL' or 'NORMAL', got {synchronous!r}")
        self.path = Path(path)
        self.synchronous = synchronous
        self._seqs: dict[str, list[int]] = {}  # counter -> [last handed out, reserved up to]
        self.changes = 0
        """Items stored (new or newer) through this object: equal values mean the holdings
        have not changed, so what is derived from them (resync's digests) may be reused."""
        self._lock_file = self._take_lock()
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, timeout=10.0)
            self._open(synchronous)
        except sqlite3.DatabaseError as exc:
            self._release_lock()
            raise StoreError(f"store {self.path}: cannot open ({exc}); the file is left "
                             "untouched") from exc
        except BaseException:
            self._release_lock()
            raise

    # --- opening and closing ------------------------------------------------------------------

    def _take_lock(self):
        lock_path = self.path.with_name(self.path.name + ".lock")
        try:
            f = open(lock_path, "a+b")  # held open for the store's lifetime
        except OSError as exc:
            raise StoreError(f"store {self.path}: cannot create lock file ({exc})") from exc
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read(512).decode(errors="replace").strip() or "?"
            f.close()
            raise StoreError(f"store {self.path} is in use by another live process (or another "
                             f"Store in this one): {holder}; each agent needs its own store "
                             "file") from None
        # who holds it, for the message above (diagnostics only: the flock is the lock)
        with contextlib.suppress(OSError):
            f.truncate(0)
            f.write(f"pid {os.getpid()} ({_cmdline()})\n".encode())
            f.flush()
        return f

    def _release_lock(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    def _open(self, synchronous: str) -> None:
        db = self._db
        mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"store {self.path}: WAL mode unavailable (got {mode!r})")
        db.execute(f"PRAGMA synchronous={synchronous}")
        version = db.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise StoreError(f"store {self.path} has schema {version}, newer than this build "
                             f"({SCHEMA_VERSION}); refusing to touch it")
        db.executescript(_SCHEMA)
        db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def close(self) -> None:
        """Close the database (idempotent). Everything acknowledged is already on disk."""
        db = getattr(self, "_db", None)
        if db is not None:
            db.close()
            self._db = None  # type: ignore[assignment]
        self._release_lock()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise StoreError(f"store {self.path} is closed")
        return self._db

    # --- items --------------------------------------------------------------------------------

    @staticmethod
    def _check(key: object, revision: object, payload: object) -> None:
        try:
            keys.check_key(key)
        except keys.InvalidKey as exc:
            raise StoreError(f"cannot store under {str(key)[:200]!r}: {exc}") from None
        if isinstance(revision, bool) or not isinstance(revision, int):
            raise TypeError(f"revision of {key!r} must be an int, got {type(revision).__name__} "
                            "(the call is put(key, revision, payload))")
        if not 0 <= revision <= MAX_REVISION:
            raise StoreError(f"revision {revision} of {key!r} is outside [0, 2**63-1]")
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload of {key!r} must be bytes, got {type(payload).__name__}")
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise StoreError(f"payload of {key!r} is {len(payload)} bytes, over "
                             f"{MAX_PAYLOAD_BYTES}")

    def put(self, key: str, revision: int, payload: bytes) -> bool:
        """Store ``payload`` as ``revision`` of ``key`` unless an equal or higher revision is
        held. True when it was stored (new or newer); once this returns, it is on disk."""
        self._check(key, revision, payload)
        cur = self._conn().execute(_UPSERT, (key, revision, bytes(payload), time.time()))
        stored = cur.rowcount == 1
        self.changes += stored
        return stored

    def put_many(self, items: Iterable[tuple[str, int, bytes]]) -> list[bool]:
        """:meth:`put` of each ``(key, revision, payload)`` in one transaction (all or none):
        much faster for a resync batch, since the disk is synced once."""
        batch = list(items)
        for key, revision, payload in batch:
            self._check(key, revision, payload)
        db = self._conn()
        now = time.time()
        stored: list[bool] = []
        db.execute("BEGIN IMMEDIATE")
        try:
            for key, revision, payload in batch:
                stored.append(db.execute(_UPSERT, (key, revision, bytes(payload), now))
                              .rowcount == 1)
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        self.changes += sum(stored)
        return stored

    def get(self, key: str) -> StoredItem | None:
        """The held item under ``key``, or None."""
        row = self._conn().execute(
            "SELECT key, payload, revision, stored_at FROM items WHERE key = ?", (key,)
        ).fetchone()
        return None if row is None else StoredItem(*row)

    def revision(self, key: str) -> int | None:
        """The held revision of ``key``, or None: enough to decide whether to fetch it."""
        row = self._conn().execute("SELECT revision FROM items WHERE key = ?", (key,)).fetchone()
        return None if row is None else int(row[0])

    def _range_query(self, columns: str, prefix: str) -> sqlite3.Cursor:
        low, high = _prefix_range(prefix)
        if high is None:
            return self._conn().execute(f"SELECT {columns} FROM items ORDER BY key")
        return self._conn().execute(
            f"SELECT {columns} FROM items WHERE key >= ? AND key < ? ORDER BY key", (low, high)
        )

    def list(self, prefix: str = "") -> list[tuple[str, int]]:
        """``(key, revision)`` of every item whose key starts with ``prefix``, in key order.

        ``prefix`` is a string prefix: end it with ``/`` (``keys.robot_prefix``) to stop at a
        chunk boundary, or ``robots/r1`` also lists ``robots/r10``.
        """
        return [(k, int(r)) for k, r in self._range_query("key, revision", prefix)]

    def revisions(self, prefix: str = "") -> dict[str, int]:
        """``key -> revision`` under ``prefix`` (what :meth:`list` returns, as a dict)."""
        return dict(self.list(prefix))

    def items(self, prefix: str = "") -> Iterator[StoredItem]:
        """Every item held under ``prefix`` when the iteration starts, in key order, each at
        its newest revision when it is yielded, payloads loaded one at a time.

        Keys are listed first and payloads fetched per key, so the caller may :meth:`put`
        while iterating (a replay that stores what it derives) without the scan skipping or
        repeating rows, and memory holds one payload, not the whole store.
        """
        for key, _ in self.list(prefix):
            item = self.get(key)
            if item is not None:
                yield item

    def count(self, prefix: str = "") -> int:
        low, high = _prefix_range(prefix)
        if high is None:
            return int(self._conn().execute("SELECT COUNT(*) FROM items").fetchone()[0])
        return int(self._conn().execute(
            "SELECT COUNT(*) FROM items WHERE key >= ? AND key < ?", (low, high)
        ).fetchone()[0])

    def digest(self, prefix: str = "") -> StoreDigest:
        """``key -> revision`` under ``prefix`` and its hash; equal hashes mean equal holdings."""
        entries = self.revisions(prefix)
        return StoreDigest(entries, digest_hash(entries))

    # --- counters -----------------------------------------------------------------------------

    def next_seq(self, name: str) -> int:
        """A number for counter ``name`` greater than every number it returned before, in this
        process or any earlier one on this file, even across SIGKILL or power loss.

        Numbers increase by one within a process; after a restart they continue past the last
        reserved block (skipping at most :data:`SEQ_BLOCK`), which receivers' replay guards
        treat as ordinary progress. One synced write per block keeps this cheap.
        """
        state = self._seqs.get(name)
        if state is None:
            floor = self._reserved(name)
            state = self._seqs[name] = [floor, floor]
        if state[0] >= state[1]:
            state[1] = self._reserve(name, state[0] + SEQ_BLOCK)
        state[0] += 1
        return state[0]

    def current_seq(self, name: str) -> int:
        """A number >= every number :meth:`next_seq` has returned for ``name`` (exactly the last
        one within this process; the reserved limit after a reopen; 0 if none ever)."""
        state = self._seqs.get(name)
        return state[0] if state is not None else self._reserved(name)

    def _reserved(self, name: str) -> int:
        row = self._conn().execute("SELECT value FROM counters WHERE name = ?", (name,)).fetchone()
        return 0 if row is None else int(row[0])

    def _reserve(self, name: str, upto: int) -> int:
        db = self._conn()
        db.execute("PRAGMA synchronous=FULL")  # this one write must survive power loss
        try:
            db.execute("INSERT INTO counters (name, value) VALUES (?, ?) "
                       "ON CONFLICT (name) DO UPDATE SET value = excluded.value", (name, upto))
        finally:
            db.execute(f"PRAGMA synchronous={self.synchronous}")
        return upto

    # --- health -------------------------------------------------------------------------------

    def integrity_check(self) -> str:
        """SQLite's own consistency check: ``"ok"`` for a healthy file."""
        return str(self._conn().execute("PRAGMA integrity_check").fetchone()[0])


__all__ = ["Store", "StoreError", "StoredItem", "StoreDigest", "SCHEMA_VERSION", "SEQ_BLOCK"]
