"""Giving the C heap's free pages back to the system (docs/agent.md, "Bounded memory").

A map build or a matching pass allocates and frees tens of MB of NumPy temporaries. glibc
keeps freed heap memory for reuse, and its mmap threshold rises to the largest block freed, so
after a few builds those temporaries come from the heap and their pages stay resident: an
agent's RSS grew with what it had once used, not with what it holds. Once a cycle the agent
asks glibc how much of its heap is free and, past :data:`KEEP_FREE_BYTES`, returns the free
pages with ``malloc_trim(0)``. The cushion keeps a build's next temporaries from faulting in
fresh pages every time. Elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

KEEP_FREE_BYTES = 64 * 2**20
"""Free heap the process may keep resident before it is handed back."""


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


class _Glibc:
    """glibc's ``malloc_trim`` and ``mallinfo2`` (either None where the C library lacks it)."""

    def __init__(self) -> None:
        self.trim = self.info = None
        if not sys.platform.startswith("linux"):
            return
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        except OSError:
            return
        trim = getattr(libc, "malloc_trim", None)
        if trim is not None:
            trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
            self.trim = trim
        info = getattr(libc, "mallinfo2", None)  # glibc 2.33 on
        if info is not None:
            info.argtypes, info.restype = [], _MallInfo2
            self.info = info


_GLIBC: _Glibc | None = None


def _glibc() -> _Glibc:
    global _GLIBC
    if _GLIBC is None:
        _GLIBC = _Glibc()
    return _GLIBC


def free_heap_bytes() -> int | None:
    """Bytes the C heap holds free (every arena), None where glibc cannot say."""
    g = _glibc()
    return int(g.info().fordblks) if g.info is not None else None


def release_free_memory(keep_bytes: int = KEEP_FREE_BYTES) -> bool:
    """Return the C heap's free pages to the system when more than ``keep_bytes`` are free
    (always, where the free amount is unknown); True when it trimmed."""
    g = _glibc()
    if g.trim is None:
        return False
    free = free_heap_bytes()
    if free is not None and free <= keep_bytes:
        return False
    g.trim(0)
    return True
