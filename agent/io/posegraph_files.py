"""Read and write 2D pose-graph benchmark files: g2o, TORO and iSAM.

Formats (one record per line, whitespace separated, ``#`` comments ignored):

* g2o: ``VERTEX_SE2 id x y theta``, ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``
  (upper triangle of the information matrix), ``FIX id``, and ``EDGE_PRIOR_SE2 i x y theta
  I11 ..`` for unary priors. Landmark records (``VERTEX_XY``, ``EDGE_SE2_XY``) are skipped.
* TORO: ``VERTEX2 id x y theta``, ``EDGE2 i j dx dy dtheta I11 I12 I22 I33 I13 I23``.
* iSAM: ``ODOMETRY``/``EDGE2 i j dx dy dtheta R11 R12 R13 R22 R23 R33`` where R is the upper
  triangular *square root* of the information matrix (information = R^T R); there are no
  vertices, so initial poses are composed from the measurements in file order (as iSAM does);
  ``LANDMARK`` records are skipped.

A file with ``VERTEX2`` records is TORO; ``EDGE2`` without them is iSAM. Malformed lines raise
``PoseGraphFormatError`` naming ``path:line`` and the reason; bad numbers (NaN, non-positive-
definite information) raise ``GraphError`` with the same location.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.geometry import compose, inverse
from agent.mapbuilder.optimizer.graph import GraphError, PoseGraph

_G2O_SKIP = {"VERTEX_XY", "EDGE_SE2_XY", "EDGE_SE2_POINTXY", "PARAMS_SE2OFFSET"}
_ISAM_SKIP = {"LANDMARK", "POINT2", "Point2d"}


class PoseGraphFormatError(ValueError):
    """A line of a pose-graph file could not be parsed (message: ``path:line: reason``)."""


@dataclass
class ReadReport:
    """What the reader saw: the detected format and the records it skipped, by tag."""

    format: str = ""
    skipped: dict[str, int] = field(default_factory=dict)


def _upper_to_matrix(u: np.ndarray) -> np.ndarray:
    """``(k, 6)`` upper triangles ``a11 a12 a13 a22 a23 a33`` -> symmetric ``(k, 3, 3)``."""
    m = np.empty((len(u), 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = u[:, 0], u[:, 1], u[:, 2]
    m[:, 1, 1], m[:, 1, 2], m[:, 2, 2] = u[:, 3], u[:, 4], u[:, 5]
    m[:, 1, 0], m[:, 2, 0], m[:, 2, 1] = u[:, 1], u[:, 2], u[:, 4]
    return m


def _sqrt_to_information(u: np.ndarray) -> np.ndarray:
    r = np.zeros((len(u), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = u[:, 0], u[:, 1], u[:, 2]
    r[:, 1, 1], r[:, 1, 2], r[:, 2, 2] = u[:, 3], u[:, 4], u[:, 5]
    return np.matmul(r.transpose(0, 2, 1), r)


def _toro_to_upper(u: np.ndarray) -> np.ndarray:
    # TORO order I11 I12 I22 I33 I13 I23 -> I11 I12 I13 I22 I23 I33
    return u[:, [0, 1, 4, 2, 5, 3]]


def _tokens(path: Path) -> list[tuple[int, list[str]]]:
    out = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            line = line.split("#", 1)[0].strip()
            if line:
                out.append((lineno, line.split()))
    return out


def _numbers(rows: list[tuple[int, list[str]]], count: int, path: Path, tag: str) -> np.ndarray:
    """Parse ``count`` numbers after the tag of each row: ``(len(rows), count)`` floats."""
    out = np.empty((len(rows), count))
    for k, (lineno, tok) in enumerate(rows):
        if len(tok) < count + 1:
            raise PoseGraphFormatError(
                f"{path}:{lineno}: {tag} needs {count} numbers, found {len(tok) - 1}"
            )
        try:
            out[k] = [float(t) for t in tok[1 : count + 1]]
        except ValueError:
            raise PoseGraphFormatError(f"{path}:{lineno}: {tag} has a non-numeric field") from None
    return out


def _ids(values: np.ndarray, rows, path: Path, tag: str) -> list[int]:
    ids = values.astype(np.int64)
    bad = (ids != values) | (ids < 0)
    if bad.any():
        lineno = rows[int(np.argmax(bad.any(axis=-1) if bad.ndim > 1 else bad))][0]
        raise PoseGraphFormatError(f"{path}:{lineno}: {tag} ids must be non-negative integers")
    return ids.tolist()


def detect_format(tags: set[str]) -> str:
    if "VERTEX_SE2" in tags or "EDGE_SE2" in tags:
        return "g2o"
    if "VERTEX2" in tags:
        return "toro"
    if tags & {"ODOMETRY", "EDGE2", "LANDMARK"}:
        return "isam"
    raise PoseGraphFormatError(f"no 2D pose records (tags seen: {sorted(tags)[:8]})")


def read_posegraph(path: str | Path, report: ReadReport | None = None) -> PoseGraph:
    """Read a g2o, TORO or iSAM 2D pose graph (format detected from its records)."""
    path = Path(path)
    rows = _tokens(path)
    report = report if report is not None else ReadReport()
    by_tag: dict[str, list[tuple[int, list[str]]]] = {}
    for row in rows:
        by_tag.setdefault(row[1][0], []).append(row)
    fmt = detect_format(set(by_tag))
    report.format = fmt
    if fmt == "isam":
        return _read_isam(path, rows, by_tag, report)
    vtag, etag = ("VERTEX_SE2", "EDGE_SE2") if fmt == "g2o" else ("VERTEX2", "EDGE2")
    known = {vtag, etag, "FIX", "EDGE_PRIOR_SE2"} if fmt == "g2o" else {vtag, etag}
    skip = _G2O_SKIP if fmt == "g2o" else set()
    for tag, tag_rows in by_tag.items():
        if tag in known:
            continue
        if tag in skip:
            report.skipped[tag] = len(tag_rows)
        else:
            raise PoseGraphFormatError(f"{path}:{tag_rows[0][0]}: unknown record {tag!r}")
    g = PoseGraph()
    vrows = by_tag.get(vtag, [])
    erows = by_tag.get(etag, [])
    e = _numbers(erows, 11, path, etag)
    ij = _ids(e[:, :2], erows, path, etag)
    upper = e[:, 5:11] if fmt == "g2o" else _toro_to_upper(e[:, 5:11])
    labels = [f"{path}:{lineno}" for lineno, _ in erows]
    if not vrows:
        # Edge-only files (e.g. SE-Sync's CSAIL.g2o): compose an initial guess, as for iSAM.
        keys, poses = _compose_initial(ij, e[:, 2:5])
        g.add_nodes(keys, poses)
        _add_edges(g, ij, e[:, 2:5], _upper_to_matrix(upper), labels)
        return g
    v = _numbers(vrows, 4, path, vtag)
    ids = _ids(v[:, 0], vrows, path, vtag)
    seen: dict[int, int] = {}
    for (lineno, _), k in zip(vrows, ids, strict=True):
        if k in seen:
            raise PoseGraphFormatError(
                f"{path}:{lineno}: duplicate vertex {k} (first on line {seen[k]})"
            )
        seen[k] = lineno
    try:
        g.add_nodes(ids, v[:, 1:4])
    except GraphError as exc:
        raise GraphError(f"{path}: {exc}") from None
    _add_edges(g, ij, e[:, 2:5], _upper_to_matrix(upper), labels)
    prow = by_tag.get("EDGE_PRIOR_SE2", [])
    if prow:
        p = _numbers(prow, 10, path, "EDGE_PRIOR_SE2")
        pid = _ids(p[:, 0], prow, path, "EDGE_PRIOR_SE2")
        info = _upper_to_matrix(p[:, 4:10])
        for (lineno, _), k, z, m in zip(prow, pid, p[:, 1:4], info, strict=True):
            try:
                g.add_prior(k, z, m)
            except GraphError as exc:
                raise GraphError(f"{path}:{lineno}: {exc}") from None
    for lineno, tok in by_tag.get("FIX", []):
        for t in tok[1:]:
            try:
                g.set_fixed(int(t))
            except (ValueError, GraphError):
                raise PoseGraphFormatError(f"{path}:{lineno}: FIX of unknown vertex {t}") from None
    return g


def _add_edges(g: PoseGraph, ij: list, z: np.ndarray, info: np.ndarray, labels: list[str]):
    if not ij:
        return
    ki = [a for a, _ in ij]
    kj = [b for _, b in ij]
    g.add_edges(ki, kj, z, info, kind="odometry", labels=labels)


def _read_isam(path: Path, rows, by_tag, report: ReadReport) -> PoseGraph:
    for tag, tag_rows in by_tag.items():
        if tag in _ISAM_SKIP:
            report.skipped[tag] = len(tag_rows)
        elif tag not in ("ODOMETRY", "EDGE2"):
            raise PoseGraphFormatError(f"{path}:{tag_rows[0][0]}: unknown record {tag!r}")
    erows = [r for r in rows if r[1][0] in ("ODOMETRY", "EDGE2")]
    e = _numbers(erows, 11, path, "EDGE2")
    ij = _ids(e[:, :2], erows, path, "EDGE2")
    z = e[:, 2:5]
    g = PoseGraph()
    keys, poses = _compose_initial(ij, z)
    g.add_nodes(keys, poses)
    labels = [f"{path}:{lineno}" for lineno, _ in erows]
    _add_edges(g, ij, z, _sqrt_to_information(e[:, 5:11]), labels)
    return g


def _compose_initial(ij: list, z: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Initial poses from composing measurements in file order (for files without vertices).

    Each edge that reaches a new node from a known one places it; an edge between two new
    nodes starts a new chain at the origin. This is the dead-reckoning guess iSAM starts from.
    """
    poses: dict[int, np.ndarray] = {}
    for (a, b), zk in zip(ij, z, strict=True):
        if a in poses and b not in poses:
            poses[b] = compose(poses[a], zk)
        elif b in poses and a not in poses:
            poses[a] = compose(poses[b], inverse(zk))
        elif a not in poses and b not in poses:
            poses[a] = np.zeros(3)
            poses[b] = compose(poses[a], zk)
    keys = sorted(poses)
    return keys, np.array([poses[k] for k in keys]).reshape(-1, 3)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def write_g2o(graph: PoseGraph, path: str | Path) -> None:
    """Write ``graph`` as g2o: vertices, FIX lines for fixed nodes, edges, and priors.

    Integer keys are written as they are; other keys are numbered in insertion order.
    """
    keys = graph.keys()
    numbered = all(isinstance(k, int | np.integer) and k >= 0 for k in keys)
    ids = {k: (int(k) if numbered else n) for n, k in enumerate(keys)}
    tri = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
    lines = []
    for k, p in zip(keys, graph.pose_array(), strict=True):
        lines.append(f"VERTEX_SE2 {ids[k]} {_fmt(p)}")
    fixed = [ids[k] for k in keys if graph.is_fixed(k)]
    if fixed:
        lines.append("FIX " + " ".join(map(str, fixed)))
    for e in graph.edges():
        upper = e.information[tri]
        if e.is_prior:
            lines.append(f"EDGE_PRIOR_SE2 {ids[e.key_i]} {_fmt(e.z)} {_fmt(upper)}")
        else:
            lines.append(f"EDGE_SE2 {ids[e.key_i]} {ids[e.key_j]} {_fmt(e.z)} {_fmt(upper)}")
    Path(path).write_text("\n".join(lines) + "\n")
