"""The agent hands freed heap pages back (``agent.runtime.memory``): a hole freed below live
memory stays resident until trimmed, and the trim gives it back; under the cushion nothing is
trimmed."""

from __future__ import annotations

from pathlib import Path

from agent.runtime.memory import free_heap_bytes, release_free_memory


def _rss_anon_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon in /proc/self/status")


def test_a_freed_hole_is_given_back():
    # 64 KiB blocks come from the heap (below glibc's mmap threshold); one more block after
    # them keeps the heap's top in use, so freeing them leaves a hole that only a trim returns
    blocks = [b"\x01" * 65536 for _ in range(1600)]  # 100 MiB, every page written
    keep_top = b"\x02" * 65536
    del blocks
    free = free_heap_bytes()
    assert free is not None and free >= 90 * 2**20
    before = _rss_anon_mb()
    assert not release_free_memory(keep_bytes=free + 1)  # within the cushion: left alone
    assert _rss_anon_mb() > before - 10
    assert release_free_memory(keep_bytes=0)
    assert _rss_anon_mb() < before - 60
    assert keep_top[0] == 2
