"""The master's lockdown policy: which submap poses to broadcast as fixed after an optimisation.

Every agent optimises the whole fleet graph, so without a common anchor their estimates would
wander apart. The master (the GCS) publishes a Lockdown for a submap whenever its pose has moved
more than a threshold since the last lockdown of it (or was never locked); every other optimiser
then holds that submap fixed at the master's pose. The thresholds keep traffic small: a submap
that the master's optimiser barely nudges is not re-broadcast. Pure computation: no I/O here.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import wrap_angle

#: the master re-locks a submap whose pose moved more than this (the one source of these
#: defaults: the agent config and the demo read them from here)
LOCKDOWN_TRANSLATION_M = 0.05
LOCKDOWN_ROTATION_DEG = 0.5


@dataclass(frozen=True, slots=True)
class LockdownOptions:
    translation_m: float = LOCKDOWN_TRANSLATION_M
    rotation_rad: float = float(np.deg2rad(LOCKDOWN_ROTATION_DEG))


@dataclass(slots=True)
class LockdownPolicy:
    """Remembers the last pose locked for each submap and decides what to lock next."""

    options: LockdownOptions = field(default_factory=LockdownOptions)
    locked: dict[Hashable, np.ndarray] = field(default_factory=dict)
    revisions: dict[Hashable, int] = field(default_factory=dict)
    _order: list = field(default_factory=list, repr=False, compare=False)
    """Keys of the last :meth:`select_array` call, aligned with ``_old``."""
    _old: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False,
                             compare=False)
    """Last locked pose of each key of ``_order`` (NaN: never locked)."""

    def restore(self, key: Hashable, pose: np.ndarray, revision: int) -> None:
        """Seed from a lockdown already in the store (after a restart)."""
        self.locked[key] = np.asarray(pose, dtype=np.float64).copy()
        self.revisions[key] = max(revision, self.revisions.get(key, -1))
        self._order = []  # the aligned copy is rebuilt from ``locked`` on the next call

    def select(
        self, poses: Mapping[Hashable, np.ndarray], eligible: Iterable[Hashable] | None = None
    ) -> list[tuple[Hashable, np.ndarray, int]]:
        """The submaps to lock now, each with its pose and new lockdown revision.

        ``eligible`` limits the choice (the master locks only submaps it holds the grid of, for
        instance); None means every key of ``poses``. The returned lockdowns are recorded, so a
        second call with the same poses returns nothing.
        """
        keys = list(poses) if eligible is None else [k for k in eligible if k in poses]
        new = np.array([poses[k] for k in keys], dtype=np.float64).reshape(-1, 3)
        return self.select_array(keys, new)

    def select_array(self, keys: list[Hashable], poses: np.ndarray
                     ) -> list[tuple[Hashable, np.ndarray, int]]:
        """:meth:`select` for ``keys`` and their poses as an ``(n, 3)`` array (the pose graph's
        own order and array: no per-key work but for the lockdowns chosen).

        The last locked poses are kept aligned with the keys of the previous call; a call
        whose keys extend those (the pose graph only appends nodes) looks up only the new
        keys, any other call rebuilds the alignment from ``locked``.
        """
        new = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        if len(keys) != len(new):
            raise ValueError(f"select_array: {len(keys)} keys but {len(new)} poses")
        if not keys:
            return []
        n0 = len(self._order)
        if len(keys) < n0 or keys[:n0] != self._order:
            n0 = 0
        old = np.full((len(keys), 3), np.nan)
        old[:n0] = self._old[:n0]
        for i in range(n0, len(keys)):
            held = self.locked.get(keys[i])
            if held is not None:
                old[i] = held
        never = np.isnan(old[:, 0])
        dxy = np.hypot(new[:, 0] - old[:, 0], new[:, 1] - old[:, 1])
        dth = np.abs(wrap_angle(new[:, 2] - old[:, 2]))
        moved = never | (dxy > self.options.translation_m) | (dth > self.options.rotation_rad)
        chosen = np.flatnonzero(moved)
        old[chosen] = new[chosen]
        self._order, self._old = list(keys), old
        out = []
        for i in chosen.tolist():
            k = keys[i]
            rev = self.revisions.get(k, -1) + 1
            self.revisions[k] = rev
            self.locked[k] = new[i].copy()
            out.append((k, new[i].copy(), rev))
        return out
