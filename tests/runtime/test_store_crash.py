"""SIGKILL a process in the middle of writing: nothing it acknowledged is lost, the file opens.

The writer acknowledges an item (prints it) only after ``Store.put`` returned, the way the
runtime publishes only after storing. The parent kills it at an arbitrary point mid-stream.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap

from agent.store import Store

WRITER = textwrap.dedent("""
    import hashlib, sys
    from agent.store import Store
    from protocol import keys

    store = Store(sys.argv[1])
    print("ready", flush=True)
    i = 0
    while True:
        robot, seq = f"r{i % 3}", i // 3
        key = keys.submap_grid("f", robot, seq % 50)   # keys repeat: later revisions replace
        rev = i
        payload = hashlib.sha256(f"{key}@{rev}".encode()).digest() * (1 + i % 40)
        if i % 7 == 0:
            store.put_many([(key, rev, payload), (keys.robot_pose("f", robot), rev, payload)])
        else:
            store.put(key, rev, payload)
        n = store.next_seq("r0")
        print(f"ack {key} {rev} {n}", flush=True)
        i += 1
""")

ACKS_BEFORE_KILL = 400


def expected_payload(key: str, rev: int) -> bytes:
    return hashlib.sha256(f"{key}@{rev}".encode()).digest() * (1 + rev % 40)


def test_sigkill_loses_nothing_acknowledged(tmp_path):
    path = tmp_path / "agent.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    acked: dict[str, int] = {}
    last_seq = 0
    try:
        assert proc.stdout.readline().strip() == "ready"
        for _ in range(ACKS_BEFORE_KILL):
            _, key, rev, seq = proc.stdout.readline().split()
            acked[key] = max(acked.get(key, -1), int(rev))
            last_seq = int(seq)
        proc.send_signal(signal.SIGKILL)  # mid-stream: the writer is inside its loop
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    with Store(path) as store:  # the lock died with the writer; reopening works
        assert store.integrity_check() == "ok"
        for key, rev in acked.items():
            item = store.get(key)
            assert item is not None, f"{key} was acknowledged but is gone"
            assert item.revision >= rev  # a later, unacknowledged revision may also be there
            assert item.payload == expected_payload(key, item.revision)
        assert store.current_seq("r0") >= last_seq
        assert store.next_seq("r0") > last_seq  # never hands out an acknowledged number again
        # and the store still takes writes
        assert store.put(next(iter(acked)), 10**9, b"after the crash")
