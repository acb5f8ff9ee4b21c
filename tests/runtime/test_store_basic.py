"""The store keeps the highest revision per key, lists by prefix, digests, and counts."""

from __future__ import annotations

import sqlite3
import threading

import pytest

from agent.store import SEQ_BLOCK, Store, StoreError
from protocol import keys
from protocol.digest import Digest, digest_hash

K1 = keys.submap_grid("f", "r1", 1)
K2 = keys.submap_meta("f", "r1", 1)
K10 = keys.submap_grid("f", "r10", 1)
KP = keys.robot_pose("f", "r2")


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "a.sqlite") as s:
        yield s


def test_highest_revision_wins_and_writes_are_idempotent(store):
    assert store.put(K1, 2, b"two")
    assert not store.put(K1, 2, b"two")  # the same message again
    assert not store.put(K1, 2, b"other")  # same revision: the first one stays
    assert not store.put(K1, 1, b"one")  # an old one, late
    assert store.get(K1).payload == b"two"
    assert store.put(K1, 3, b"three")
    item = store.get(K1)
    assert (item.key, item.payload, item.revision) == (K1, b"three", 3)
    assert store.revision(K1) == 3 and store.revision(K2) is None and store.get(K2) is None


def test_listing_by_prefix_respects_chunks(store):
    for key in (K1, K2, K10, KP):
        store.put(key, 1, key.encode())
    assert [k for k, _ in store.list(keys.robot_prefix("f", "r1"))] == sorted([K1, K2])
    assert {k for k, _ in store.list("magicmap/f/robots/r1")} == {K1, K2, K10}
    assert store.count(keys.fleet_prefix("f")) == 4 and store.count() == 4
    assert store.list(keys.fleet_prefix("g")) == []
    assert [i.payload for i in store.items(keys.robot_prefix("f", "r2"))] == [KP.encode()]


def test_digest_matches_the_protocol_digest(store, tmp_path):
    for rev, key in enumerate((K1, K2, KP)):
        store.put(key, rev, b"x")
    d = store.digest(keys.fleet_prefix("f"))
    assert d.entries == {K1: 0, K2: 1, KP: 2} and d.count == 3
    assert d.hash == digest_hash(d.entries) == Digest.of("a", 0.0, d.entries).hash
    # a second store filled in another order holds the same: same hash
    with Store(tmp_path / "b.sqlite") as other:
        for rev, key in reversed(list(enumerate((K1, K2, KP)))):
            other.put(key, rev, b"y")
        assert other.digest().hash == d.hash
        other.put(KP, 3, b"z")
        assert other.digest().hash != d.hash


def test_put_many_is_one_transaction(store):
    assert store.put_many([(K1, 1, b"a"), (K2, 1, b"b"), (K1, 0, b"old")]) == [True, True, False]
    with pytest.raises(StoreError):
        store.put_many([(KP, 1, b"a"), ("not/a/key", 1, b"b")])
    assert store.get(KP) is None  # nothing of the failed batch was written


@pytest.mark.parametrize("args", [("not/a/key", 1, b"x"), (K1, -1, b"x"), (K1, 2**63, b"x"),
                                  ("magicmap/f/robots/*/pose", 1, b"x")])
def test_bad_items_are_refused(store, args):
    with pytest.raises(StoreError):
        store.put(*args)


def test_swapped_arguments_fail_loudly(store):
    with pytest.raises(TypeError, match="put\\(key, revision, payload\\)"):
        store.put(K1, b"payload", 3)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        store.put(K1, 3, "text")  # type: ignore[arg-type]


@pytest.mark.parametrize("synchronous", ["NORMAL", "FULL"])
def test_counters_and_items_survive_reopening(tmp_path, synchronous):
    path = tmp_path / "agent.sqlite"
    with Store(path, synchronous=synchronous) as s:
        assert [s.next_seq("r1") for _ in range(3)] == [1, 2, 3]
        assert s.current_seq("r1") == 3
        assert s.next_seq("other") == 1
        s.put(K1, 5, b"grid")
    with Store(path, synchronous=synchronous) as s:
        assert s.current_seq("r1") >= 3
        after = s.next_seq("r1")
        assert 3 < after <= 3 + SEQ_BLOCK + 1  # continues past everything handed out
        assert s.next_seq("r1") == after + 1
        assert s.current_seq("nobody") == 0
        assert s.get(K1).payload == b"grid"
        assert s.integrity_check() == "ok"
        assert s._conn().execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_sequence_numbers_cross_block_boundaries(tmp_path):
    path = tmp_path / "agent.sqlite"
    with Store(path) as s:
        issued = [s.next_seq("r1") for _ in range(SEQ_BLOCK + 5)]
    with Store(path) as s:
        issued += [s.next_seq("r1") for _ in range(3)]
    assert issued == sorted(set(issued)) and issued[:SEQ_BLOCK + 5] == list(range(1, SEQ_BLOCK + 6))


def test_one_process_per_file(tmp_path):
    path = tmp_path / "a.sqlite"
    with Store(path), pytest.raises(StoreError, match="in use"):
        Store(path)
    Store(path).close()  # free again once closed


def test_not_a_database_is_refused_and_left_alone(tmp_path):
    path = tmp_path / "junk.sqlite"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="cannot open"):
        Store(path)
    assert path.read_bytes() == b"this is not sqlite" * 100


def test_store_belongs_to_its_thread(store):
    errors = []

    def other_thread():
        try:
            store.get(K1)
        except sqlite3.ProgrammingError as exc:
            errors.append(exc)

    t = threading.Thread(target=other_thread)
    t.start()
    t.join()
    assert errors


def test_closed_store_says_so(tmp_path):
    s = Store(tmp_path / "c.sqlite")
    s.close()
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.get(K1)


def test_writing_while_iterating_neither_skips_nor_repeats(store):
    store.put_many([(keys.submap_grid("f", "r1", i), 1, b"v1") for i in range(600)])
    seen = []
    for item in store.items(keys.fleet_prefix("f")):
        seen.append(item.key)
        store.put(item.key, 2, b"v2")  # rewrite the current row
        store.put(keys.submap_meta("f", "r9", len(seen)), 1, b"new")  # and add others
    assert len(seen) == len(set(seen)) == 600
    assert all(store.revision(k) == 2 for k in seen)
