"""The free ranges of one pool of the submap store: first fit, neighbours merged on free.

The store (:class:`.packing.PackedSubmaps`) keeps the submaps a render draws and evicts the
least recently drawn when a new grid finds no room; freed ranges are reused in place, so an
incremental render uploads only the grids new to the store, not the whole working set.
"""

from __future__ import annotations

import bisect


class FreeRanges:
    """Unit ranges ``[start, start + length)`` of a pool of ``size`` units not in use."""

    def __init__(self, size: int, used: int = 0) -> None:
        self.starts: list[int] = []
        self.lengths: list[int] = []
        if size > used:
            self.starts.append(int(used))
            self.lengths.append(int(size - used))

    def take(self, n: int) -> int | None:
        """The start of ``n`` units taken from the first range that holds them (None: no
        range does). Zero units take nothing and start at 0."""
        if n <= 0:
            return 0
        for i, length in enumerate(self.lengths):
            if length >= n:
                at = self.starts[i]
                if length == n:
                    del self.starts[i], self.lengths[i]
                else:
                    self.starts[i] += n
                    self.lengths[i] -= n
                return at
        return None

    def give(self, at: int, n: int) -> None:
        """Return ``[at, at + n)`` (taken before), merged with the ranges beside it."""
        if n <= 0:
            return
        i = bisect.bisect_left(self.starts, at)
        if i > 0 and self.starts[i - 1] + self.lengths[i - 1] == at:  # joins the one before
            i -= 1
            self.lengths[i] += n
        else:
            self.starts.insert(i, at)
            self.lengths.insert(i, n)
        if i + 1 < len(self.starts) and self.starts[i] + self.lengths[i] == self.starts[i + 1]:
            self.lengths[i] += self.lengths[i + 1]
            del self.starts[i + 1], self.lengths[i + 1]

    def copy(self) -> FreeRanges:
        """The same ranges, to take from without touching these."""
        out = FreeRanges(0)
        out.starts, out.lengths = list(self.starts), list(self.lengths)
        return out

    @property
    def free(self) -> int:
        return sum(self.lengths)
