"""The pose graph: submap poses, relative constraints and unary priors, stored as arrays.

Nodes are submap poses ``(x, y, theta)`` in the fleet frame, addressed by any hashable key (the
agent uses ``SubmapId``). A relative constraint i->j measures ``relative(x_i, x_j)`` with a 3x3
information matrix in the frame of i; a prior measures a pose directly in the fleet frame (GPS,
compass). Everything is kept in growable NumPy arrays so the optimiser can evaluate all
constraints with a handful of vectorised calls, and so adding one submap and a few constraints
costs microseconds, not a rebuild.

Every mutating call validates first and only then writes, so a rejected call (``GraphError``)
leaves the graph exactly as it was.
"""

from __future__ import annotations

import itertools
from collections.abc import Hashable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.geometry import wrap_angle
from agent.mapbuilder.optimizer.residuals import between_linearize, chi2, prior_linearize
from agent.mapbuilder.optimizer.robust import RobustKernel, as_kernel, costs_and_weights
from agent.mapbuilder.optimizer.tables import (
    GraphError,
    _check_information,
    _check_vectors,
    _stack,
    _Table,
)

Key = Hashable

# Structure versions are unique across every graph of the process, so a cache keyed by the
# version alone can never confuse two graphs.
_VERSIONS = itertools.count(1)


@dataclass(frozen=True)
class Edge:
    """A read-only view of one constraint. ``key_j`` is None for a unary prior."""

    edge_id: Hashable
    key_i: Key
    key_j: Key | None
    z: NDArray[np.float64]
    information: NDArray[np.float64]
    kind: str
    robust: RobustKernel | None

    @property
    def is_prior(self) -> bool:
        return self.key_j is None


class PoseGraph:
    """Submap poses and the constraints between them (see the module docstring)."""

    def __init__(self) -> None:
        self._keys: list[Key] = []
        self._index: dict[Key, int] = {}
        self._poses = np.zeros((16, 3))
        self._fixed = np.zeros(16, dtype=bool)
        self._adj: list[set[Hashable]] = []
        self._edges = _Table()
        self._priors = _Table()
        # edge id -> (is_prior, slot)
        self._slot: dict[Hashable, tuple[bool, int]] = {}
        self._next_auto = 0
        # Bumped on every change of structure (nodes, edges, fixed set); the optimiser caches
        # its sparsity pattern and ordering against it.
        self.structure_version = next(_VERSIONS)
        # Counts removals and unfixes: while it is unchanged the graph has only grown, which
        # lets the optimiser update rather than recompute parts of its pattern.
        self.shrinks = 0

    # ----------------------------------------------------------------- nodes
    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._index

    def __iter__(self) -> Iterator[Key]:
        return iter(self._keys)

    def keys(self) -> list[Key]:
        return list(self._keys)

    def add_node(self, key: Key, pose: ArrayLike, fixed: bool = False) -> None:
        """Add a pose; ``fixed`` nodes are held exactly by the optimiser (master lockdowns)."""
        try:
            hash(key)
        except TypeError:
            raise GraphError(f"node {key!r}: node keys must be hashable") from None
        if key in self._index:
            raise GraphError(f"node {key!r}: duplicate node id")
        p = self._pose_array(pose, f"node {key!r}")
        n = len(self._keys)
        if n == len(self._poses):
            self._poses = np.concatenate([self._poses, np.zeros_like(self._poses)])
            self._fixed = np.concatenate([self._fixed, np.zeros_like(self._fixed)])
        self._poses[n] = p
        self._fixed[n] = fixed
        self._keys.append(key)
        self._index[key] = n
        self._adj.append(set())
        self.structure_version = next(_VERSIONS)

    def add_nodes(self, keys: list[Key], poses: ArrayLike) -> None:
        """Add many poses at once (file readers); all-or-nothing."""
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        if len(p) != len(keys):
            raise GraphError(f"add_nodes: {len(keys)} keys but {len(p)} poses")
        seen = set(self._index)
        for k in keys:
            if k in seen:
                raise GraphError(f"node {k!r}: duplicate node id")
            seen.add(k)
        p = _check_vectors(p, [f"node {k!r}" for k in keys], "pose") if len(p) else p
        n0, n1 = len(self._keys), len(self._keys) + len(keys)
        if n1 > len(self._poses):
            cap = max(n1, 2 * len(self._poses))
            poses_new = np.zeros((cap, 3))
            poses_new[:n0] = self._poses[:n0]
            fixed_new = np.zeros(cap, dtype=bool)
            fixed_new[:n0] = self._fixed[:n0]
            self._poses, self._fixed = poses_new, fixed_new
        self._poses[n0:n1] = p
        self._fixed[n0:n1] = False
        self._keys.extend(keys)
        self._index.update({k: n0 + t for t, k in enumerate(keys)})
        self._adj.extend(set() for _ in keys)
        self.structure_version = next(_VERSIONS)

    def _pose_array(self, pose: ArrayLike, name: str) -> NDArray:
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (3,):
            raise GraphError(f"{name}: pose must be (x, y, theta), got shape {p.shape}")
        if not np.isfinite(p).all():
            raise GraphError(f"{name}: pose has NaN or infinite entries")
        return np.array([p[0], p[1], wrap_angle(p[2])])

    def _idx(self, key: Key, where: str) -> int:
        try:
            return self._index[key]
        except (KeyError, TypeError):
            raise GraphError(f"{where}: unknown node {key!r}") from None

    def pose(self, key: Key) -> NDArray[np.float64]:
        return self._poses[self._idx(key, "pose")].copy()

    def set_pose(self, key: Key, pose: ArrayLike) -> None:
        i = self._idx(key, "set_pose")
        self._poses[i] = self._pose_array(pose, f"node {key!r}")

    def poses(self) -> dict[Key, NDArray[np.float64]]:
        return {k: self._poses[i].copy() for i, k in enumerate(self._keys)}

    def pose_array(self) -> NDArray[np.float64]:
        """All poses ``(n, 3)`` in insertion order (a copy), matching ``keys()``."""
        return self._poses[: len(self._keys)].copy()

    def set_fixed(self, key: Key, pose: ArrayLike | None = None) -> None:
        """Hold ``key`` exactly (optionally at ``pose``) in every later optimisation."""
        i = self._idx(key, "set_fixed")
        p = None if pose is None else self._pose_array(pose, f"node {key!r}")
        if p is not None:
            self._poses[i] = p
        if not self._fixed[i]:
            self._fixed[i] = True
            self.structure_version = next(_VERSIONS)

    def unfix(self, key: Key) -> None:
        i = self._idx(key, "unfix")
        if self._fixed[i]:
            self._fixed[i] = False
            self.shrinks += 1
            self.structure_version = next(_VERSIONS)

    def is_fixed(self, key: Key) -> bool:
        return bool(self._fixed[self._idx(key, "is_fixed")])

    # ----------------------------------------------------------------- edges
    def _new_ids(self, edge_ids: list[Hashable | None], names: list[str]) -> list[Hashable]:
        out, seen = [], set()
        for eid, name in zip(edge_ids, names, strict=True):
            if eid is None:
                while self._next_auto in self._slot or self._next_auto in seen:
                    self._next_auto += 1
                eid = self._next_auto
                self._next_auto += 1
            else:
                try:
                    hash(eid)
                except TypeError:
                    raise GraphError(f"{name}: edge id {eid!r} is not hashable") from None
                if eid in self._slot or eid in seen:
                    raise GraphError(f"{name}: duplicate edge id {eid!r}")
            seen.add(eid)
            out.append(eid)
        return out

    def add_edge(
        self,
        key_i: Key,
        key_j: Key,
        z: ArrayLike,
        information: ArrayLike,
        kind: str = "odometry",
        robust: RobustKernel | str | None = None,
        edge_id: Hashable | None = None,
    ) -> Hashable:
        """Add a constraint i->j measuring ``relative(x_i, x_j)``; returns its edge id."""
        return self.add_edges([key_i], [key_j], [z], [information], kind, robust, [edge_id])[0]

    def add_edges(
        self,
        keys_i: list[Key],
        keys_j: list[Key],
        z: ArrayLike,
        information: ArrayLike,
        kind: str = "odometry",
        robust: RobustKernel | str | None = None,
        edge_ids: list[Hashable | None] | None = None,
        labels: list[str] | None = None,
    ) -> list[Hashable]:
        """Add many relative constraints at once, all-or-nothing; returns their edge ids.

        ``labels`` (e.g. "file.g2o:12") are prefixed to error messages to say where an edge
        came from.
        """
        k = len(keys_i)
        if edge_ids is None:
            edge_ids = [None] * k
        names = [
            f"edge {e!r} ({a!r}->{b!r})" if e is not None else f"edge {a!r}->{b!r}"
            for e, a, b in zip(edge_ids, keys_i, keys_j, strict=True)
        ]
        if labels is not None:
            names = [f"{lab}: {n}" for lab, n in zip(labels, names, strict=True)]
        if k == 0:
            return []
        try:
            kernel = as_kernel(robust)
        except ValueError as exc:
            raise GraphError(f"{names[0]}: {exc}") from None
        idx_i = [self._idx(a, n) for a, n in zip(keys_i, names, strict=True)]
        idx_j = [self._idx(b, n) for b, n in zip(keys_j, names, strict=True)]
        for a, b, n in zip(idx_i, idx_j, names, strict=True):
            if a == b:
                raise GraphError(f"{n}: an edge must join two different nodes")
        zz = _check_vectors(_stack(z, k, (3,), names[0], "measurement"), names, "measurement")
        info = _check_information(
            _stack(information, k, (3, 3), names[0], "information"), names
        )
        ids = self._new_ids(edge_ids, names)
        rows = self._edges.append(ids, idx_i, idx_j, zz, info, [kind] * k, [kernel] * k)
        for eid, slot, a, b in zip(ids, rows, idx_i, idx_j, strict=True):
            self._slot[eid] = (False, slot)
            self._adj[a].add(eid)
            self._adj[b].add(eid)
        self.structure_version = next(_VERSIONS)
        return ids

    def add_prior(
        self,
        key: Key,
        z: ArrayLike,
        information: ArrayLike,
        kind: str = "gps",
        edge_id: Hashable | None = None,
    ) -> Hashable:
        """Add a unary constraint measuring the pose of ``key`` in the fleet frame."""
        name = f"prior {edge_id!r} on {key!r}" if edge_id is not None else f"prior on {key!r}"
        i = self._idx(key, name)
        zz = _check_vectors(_stack(z, 1, (3,), name, "measurement"), [name], "measurement")
        info = _check_information(_stack(information, 1, (3, 3), name, "information"), [name])
        (eid,) = self._new_ids([edge_id], [name])
        (slot,) = self._priors.append([eid], [i], [i], zz, info, [kind], [None])
        self._slot[eid] = (True, slot)
        self._adj[i].add(eid)
        self.structure_version = next(_VERSIONS)
        return eid

    def remove_edge(self, edge_id: Hashable) -> None:
        """Remove a relative constraint or a prior by id."""
        try:
            is_prior, slot = self._slot[edge_id]
        except (KeyError, TypeError):
            raise GraphError(f"remove_edge: unknown edge id {edge_id!r}") from None
        table = self._priors if is_prior else self._edges
        a, b = int(table.i[slot]), int(table.j[slot])
        self._adj[a].discard(edge_id)
        self._adj[b].discard(edge_id)
        del self._slot[edge_id]
        moved = table.remove(slot)
        if moved is not None:
            self._slot[moved] = (is_prior, slot)
        self.shrinks += 1
        self.structure_version = next(_VERSIONS)

    def edge(self, edge_id: Hashable) -> Edge:
        try:
            is_prior, s = self._slot[edge_id]
        except (KeyError, TypeError):
            raise GraphError(f"edge: unknown edge id {edge_id!r}") from None
        t = self._priors if is_prior else self._edges
        return Edge(
            edge_id,
            self._keys[t.i[s]],
            None if is_prior else self._keys[t.j[s]],
            t.z[s].copy(),
            t.info[s].copy(),
            t.kinds[s],
            t.kernels[s],
        )

    def edges(self) -> list[Edge]:
        """Every relative constraint, then every prior."""
        return [self.edge(e) for e in self._edges.ids + self._priors.ids]

    def edge_ids(self) -> list[Hashable]:
        """Ids of the relative constraints in table order (the order of ``arrays()``)."""
        return list(self._edges.ids)

    def edges_of(self, key: Key) -> list[Hashable]:
        """Ids of every constraint (relative or prior) touching ``key``."""
        return list(self._adj[self._idx(key, "edges_of")])

    @property
    def num_edges(self) -> int:
        return self._edges.n

    @property
    def num_priors(self) -> int:
        return self._priors.n

    # ----------------------------------------------------------------- arrays for the solver
    def arrays(self) -> dict[str, Any]:
        """Views of the internal arrays (do not write): poses, fixed, edge and prior columns."""
        n, m, p = len(self._keys), self._edges.n, self._priors.n
        e, q = self._edges, self._priors
        return {
            "poses": self._poses[:n], "fixed": self._fixed[:n],
            "ei": e.i[:m], "ej": e.j[:m], "ez": e.z[:m], "einfo": e.info[:m],
            "ercode": e.rcode[:m], "erwidth": e.rwidth[:m],
            "pi": q.i[:p], "pz": q.z[:p], "pinfo": q.info[:p], "shrinks": self.shrinks,
        }

    def _write_poses(self, poses: NDArray) -> None:
        n = len(self._keys)
        self._poses[:n] = poses
        self._poses[:n, 2] = wrap_angle(self._poses[:n, 2])

    # ----------------------------------------------------------------- cost
    def _chi2(self, poses: NDArray | None = None) -> tuple[NDArray, NDArray]:
        a = self.arrays()
        x = (a["poses"] if poses is None else poses).T
        re, _, _ = between_linearize(x[:, a["ei"]], x[:, a["ej"]], a["ez"].T, jacobians=False)
        rp, _ = prior_linearize(x[:, a["pi"]], a["pz"].T, jacobians=False)
        ce = chi2(re, a["einfo"].transpose(1, 2, 0))
        cp = chi2(rp, a["pinfo"].transpose(1, 2, 0))
        return ce, cp

    def cost(self, poses: NDArray | None = None) -> float:
        """``sum rho_e`` over constraints: ``0.5 * sum r^T Omega r`` when no kernel is robust.

        This is the number gtsam's ``graph.error(values)`` gives for the same graph.
        """
        a = self.arrays()
        ce, cp = self._chi2(poses)
        rho, _ = costs_and_weights(ce, a["ercode"], a["erwidth"])
        return float(rho.sum() + 0.5 * cp.sum())

    def cost_of_slots(self, slots: NDArray) -> float:
        """Cost of the relative constraints in the given table rows (the solver's constants)."""
        a = self.arrays()
        x = a["poses"].T
        ei, ej = a["ei"][slots], a["ej"][slots]
        re, _, _ = between_linearize(x[:, ei], x[:, ej], a["ez"][slots].T, jacobians=False)
        ce = chi2(re, a["einfo"][slots].transpose(1, 2, 0))
        rho, _ = costs_and_weights(ce, a["ercode"][slots], a["erwidth"][slots])
        return float(rho.sum())

    def edge_errors(self) -> dict[Hashable, float]:
        """``r^T Omega r`` (chi-square, before any robust kernel) of every constraint by id."""
        ce, cp = self._chi2()
        out = dict(zip(self._edges.ids, ce.tolist(), strict=True))
        out.update(zip(self._priors.ids, cp.tolist(), strict=True))
        return out

    # ----------------------------------------------------------------- subgraphs
    def neighbourhood(self, keys: Iterable[Key], depth: int) -> PoseGraph:
        """A copy of the nodes within ``depth`` edges of ``keys`` and the constraints among them.

        Nodes on the boundary (with an edge leaving the neighbourhood) are fixed in the copy, so
        optimising it moves only the inside while respecting the rest of the graph. The search
        is a vectorised breadth-first expansion over the edge arrays (the matcher's validation
        calls this for every candidate), and the copy reuses the validated rows as they are.
        """
        seeds = [self._idx(k, "neighbourhood") for k in keys]
        n = len(self._keys)
        e, q = self._edges, self._priors
        ei, ej = e.i[: e.n], e.j[: e.n]
        inside = np.zeros(n, dtype=bool)
        inside[seeds] = True
        for _ in range(max(depth, 0)):
            grown = inside.copy()
            grown[ej[inside[ei]]] = True
            grown[ei[inside[ej]]] = True
            if np.array_equal(grown, inside):
                break
            inside = grown
        nodes = np.flatnonzero(inside)
        edge_rows = np.flatnonzero(inside[ei] & inside[ej])
        leaving = inside[ei] != inside[ej]
        boundary = np.zeros(n, dtype=bool)
        boundary[ei[leaving]] = True
        boundary[ej[leaving]] = True
        prior_rows = np.flatnonzero(inside[q.i[: q.n]])
        sub = PoseGraph()
        sub.add_nodes([self._keys[u] for u in nodes], self._poses[nodes])
        sub._fixed[: len(nodes)] = self._fixed[nodes] | boundary[nodes]
        remap = np.full(n, -1, dtype=np.int64)
        remap[nodes] = np.arange(len(nodes))
        for table, target, rows in ((e, sub._edges, edge_rows), (q, sub._priors, prior_rows)):
            ids = [table.ids[r] for r in rows]
            slots = target.append(ids, remap[table.i[rows]], remap[table.j[rows]], table.z[rows],
                                  table.info[rows], [table.kinds[r] for r in rows],
                                  [table.kernels[r] for r in rows])
            is_prior = table is q
            for eid, slot, a, b in zip(ids, slots, target.i[slots], target.j[slots], strict=True):
                sub._slot[eid] = (is_prior, slot)
                sub._adj[a].add(eid)
                sub._adj[b].add(eid)
        sub._next_auto = self._next_auto
        sub.structure_version = next(_VERSIONS)
        return sub

    def copy(self) -> PoseGraph:
        """A deep copy (poses, fixed flags, constraints and ids). The rows were validated when
        they were added, so they are copied as they are (a matching pass copies thousands)."""
        sub = PoseGraph()
        sub._keys = list(self._keys)
        sub._index = dict(self._index)
        sub._poses = self._poses.copy()
        sub._fixed = self._fixed.copy()
        sub._edges = self._edges.copy()
        sub._priors = self._priors.copy()
        sub._slot = dict(self._slot)
        sub._adj = [set(s) for s in self._adj]
        sub._next_auto = self._next_auto
        sub.structure_version = next(_VERSIONS)
        return sub
