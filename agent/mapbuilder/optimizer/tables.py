"""The pose graph's storage: growable constraint columns and the checks every input passes
before anything is written (``graph.PoseGraph`` uses them; docs/optimizer.md).
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.geometry import wrap_angle
from agent.mapbuilder.optimizer.robust import RobustKernel


class GraphError(ValueError):
    """Invalid graph input (bad numbers, unknown node, duplicate id); the graph is unchanged."""


class _Table:
    """Growable column arrays of constraints; removal moves the last row into the hole."""

    def __init__(self) -> None:
        self.n = 0
        cap = 16
        self.i = np.zeros(cap, dtype=np.int64)
        self.j = np.zeros(cap, dtype=np.int64)
        self.z = np.zeros((cap, 3))
        self.info = np.zeros((cap, 3, 3))
        self.rcode = np.zeros(cap, dtype=np.int8)
        self.rwidth = np.ones(cap)
        self.ids: list[Hashable] = []
        self.kinds: list[str] = []
        self.kernels: list[RobustKernel | None] = []

    _COLUMNS = ("i", "j", "z", "info", "rcode", "rwidth")

    def _grow(self, need: int) -> None:
        cap = len(self.i)
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in self._COLUMNS:
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)

    def append(self, ids, i, j, z, info, kinds, kernels) -> range:
        k = len(ids)
        self._grow(self.n + k)
        s = slice(self.n, self.n + k)
        self.i[s], self.j[s], self.z[s], self.info[s] = i, j, z, info
        self.rcode[s] = [0 if r is None else r.code for r in kernels]
        self.rwidth[s] = [1.0 if r is None else r.width for r in kernels]
        self.ids.extend(ids)
        self.kinds.extend(kinds)
        self.kernels.extend(kernels)
        start = self.n
        self.n += k
        return range(start, self.n)

    def copy(self) -> _Table:
        """A deep copy (the rows are already validated: nothing is checked again)."""
        out = _Table.__new__(_Table)
        out.n = self.n
        for name in self._COLUMNS:
            setattr(out, name, getattr(self, name).copy())
        out.ids, out.kinds, out.kernels = list(self.ids), list(self.kinds), list(self.kernels)
        return out

    def remove(self, slot: int) -> Hashable | None:
        """Remove row ``slot``; return the id of the row moved into it (None if it was last)."""
        last = self.n - 1
        moved = None
        if slot != last:
            for name in self._COLUMNS:
                arr = getattr(self, name)
                arr[slot] = arr[last]
            self.ids[slot] = self.ids[last]
            self.kinds[slot] = self.kinds[last]
            self.kernels[slot] = self.kernels[last]
            moved = self.ids[slot]
        self.ids.pop()
        self.kinds.pop()
        self.kernels.pop()
        self.n = last
        return moved


def _check_information(info: NDArray, names: list[str]) -> NDArray:
    """Validate a stack ``(k, 3, 3)`` of information matrices; return them symmetrised."""
    if info.shape[1:] != (3, 3):
        raise GraphError(f"{names[0]}: information must be 3x3, got shape {info.shape[1:]}")
    bad = ~np.isfinite(info).all(axis=(1, 2))
    if bad.any():
        raise GraphError(f"{names[int(np.argmax(bad))]}: information has NaN or infinite entries")
    asym = np.abs(info - info.transpose(0, 2, 1)).max(axis=(1, 2))
    scale = np.abs(info).max(axis=(1, 2))
    bad = asym > 1e-6 * np.maximum(scale, 1e-300)
    if bad.any():
        raise GraphError(f"{names[int(np.argmax(bad))]}: information matrix is not symmetric")
    sym = 0.5 * (info + info.transpose(0, 2, 1))
    eig_min = np.linalg.eigvalsh(sym)[:, 0]
    bad = ~(eig_min > 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise GraphError(
            f"{names[k]}: information matrix is not positive definite "
            f"(smallest eigenvalue {eig_min[k]:.3g})"
        )
    return sym


def _stack(value: ArrayLike, k: int, shape: tuple[int, ...], name: str, what: str) -> NDArray:
    """``value`` as ``(k, *shape)`` floats, or a GraphError saying what shape was wrong."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GraphError(f"{name}: {what} is not numeric") from None
    if arr.shape == shape and k == 1:
        return arr[None]
    if arr.shape != (k, *shape):
        want = "(x, y, theta)" if shape == (3,) else "3x3"
        raise GraphError(f"{name}: {what} must be {want}, got shape {arr.shape}")
    return arr


def _check_vectors(z: NDArray, names: list[str], what: str) -> NDArray:
    if z.ndim != 2 or z.shape[1] != 3:
        raise GraphError(f"{names[0]}: {what} must be (x, y, theta), got shape {z.shape[1:]}")
    bad = ~np.isfinite(z).all(axis=1)
    if bad.any():
        raise GraphError(f"{names[int(np.argmax(bad))]}: {what} has NaN or infinite entries")
    out = z.astype(np.float64, copy=True)
    out[:, 2] = wrap_angle(out[:, 2])
    return out
