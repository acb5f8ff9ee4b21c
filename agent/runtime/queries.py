"""What an agent answers on its queryables: a pose-graph snapshot and the global map.

``agents/<id>/graph`` replies with JSON (people read it: ``magicmap query graph``), and
``agents/<id>/map`` with a PNG (default) or raw tiles. Map parameters (Zenoh selector
parameters, ``key?region=x0,y0,x1,y1;channel=r;resolution=0.2;format=png``):

- ``region``: fleet-frame window in metres; default the whole map.
- ``channel``: ``grey`` (the PNG default: occupancy as people read it, free white, unknown grey,
  occupied black), ``rgb`` (the raw default: the three channels), ``r`` (occupancy likelihood),
  ``g`` (navigation cost), ``b`` (vertical).
- ``resolution``: metres per output cell, a multiple of the map's 10 cm (block-sampled).
- ``format``: ``png`` or ``raw`` (msgpack: shape, origin, resolution, zstd channel bytes).

Replies carry their Zenoh encoding (:func:`map_encoding`; the graph is ``application/json``).
"""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np
import zstandard

from agent.geometry import compose
from agent.runtime.fleet_graph import FleetGraph


def graph_snapshot(graph: FleetGraph, agent: str, now: float, master: bool,
                   robots: dict[str, Any] | None = None) -> dict[str, Any]:
    """Nodes (pose, fixed, closed, revision), edges and counts, as plain JSON values; with
    ``robots`` (robot -> its latest ``RobotPose``), where each robot is: its submap, its pose
    in it and, when that submap is placed, in the fleet frame."""
    g = graph.graph
    nodes = []
    for sid, pose in g.poses().items():
        sm = graph.submaps.get(sid)
        nodes.append({
            "robot": sid.robot, "seq": int(sid.seq), "pose": [float(v) for v in pose],
            "fixed": bool(g.is_fixed(sid)), "grid": sm is not None,
            "closed": bool(sm.closed) if sm is not None else False,
            "revision": int(sm.revision) if sm is not None else -1,
        })
    edges = [{"id": eid, "kind": kind, "frm": [f.robot, int(f.seq)], "to": [t.robot, int(t.seq)]}
             for eid, kind, f, t in graph.edge_list()]
    kinds: dict[str, int] = {}
    for _eid, kind, _f, _t in graph.edge_list():
        kinds[kind] = kinds.get(kind, 0) + 1
    for p in graph.priors.values():
        kinds[p.kind] = kinds.get(p.kind, 0) + 1
    placed = g.poses()
    where = {}
    for robot, rp in sorted((robots or {}).items()):
        base = placed.get(rp.submap)
        where[robot] = {"submap": int(rp.submap_seq), "pose": [float(v) for v in rp.pose],
                        "stamp": float(rp.stamp),
                        "global": None if base is None else
                        [float(v) for v in compose(np.asarray(base), np.asarray(rp.pose))]}
    return {
        "agent": agent, "master": master, "stamp": now, "nodes": nodes, "edges": edges,
        "robots": where,
        "constraints": len(graph.relatives) + len(graph.priors), "constraint_kinds": kinds,
        "pending_edges": len(graph.pending_edges()), "lockdowns": len(graph.lockdowns),
        "submaps": len(graph.submaps),
        "closed_submaps": sum(1 for s in graph.submaps.values() if s.closed),
    }


def render_map(graph: FleetGraph, builder):
    """Fuse every placed submap at its current pose into the global map with ``builder`` (a
    ``MapBuilder``, kept by the agent so its tile cache makes re-renders incremental)."""
    poses = graph.poses()
    submaps = {sid: sm for sid, sm in graph.submaps.items() if sid in poses}
    return builder.render(submaps, {sid: poses[sid] for sid in submaps})


GREY = "grey"

ENCODINGS = {"png": "image/png", "raw": "application/msgpack", "json": "application/json"}
"""The Zenoh encoding of each reply format."""


def map_channel(params: dict[str, str]) -> str:
    """The channel a map query asks for: ``grey`` for a PNG and ``rgb`` for raw by default."""
    fmt = params.get("format", "png").lower()
    return params.get("channel", GREY if fmt == "png" else "rgb").lower()


def map_encoding(params: dict[str, str]) -> str:
    fmt = params.get("format", "png").lower()
    if fmt not in ("png", "raw"):
        raise ValueError(f"format must be png or raw, got {fmt!r}")
    return ENCODINGS[fmt]


def _channels(gmap, channel: str) -> np.ndarray:
    if channel == GREY:
        return 255 - gmap.r  # free white, unknown mid-grey, occupied black
    if channel == "rgb":
        return np.stack([gmap.r, gmap.g, gmap.b], axis=-1)
    if channel in ("r", "g", "b"):
        return getattr(gmap, channel)
    raise ValueError(f"channel must be grey, rgb, r, g or b, got {channel!r}")


def crop(gmap, params: dict[str, str]) -> tuple[np.ndarray, tuple[float, float], float]:
    """The map's cells for ``params`` (region, channel, resolution) with origin and cell size."""
    data = _channels(gmap, map_channel(params))
    res0 = float(gmap.resolution)
    ox, oy = float(gmap.origin[0]), float(gmap.origin[1])
    if "region" in params:
        try:
            x0, y0, x1, y1 = (float(v) for v in params["region"].split(","))
        except ValueError:
            raise ValueError(
                f"region must be x0,y0,x1,y1 in metres, got {params['region']!r}") from None
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"region {params['region']!r} is empty")
        c0 = int(np.clip(np.floor((x0 - ox) / res0), 0, data.shape[1]))
        c1 = int(np.clip(np.ceil((x1 - ox) / res0), 0, data.shape[1]))
        r0 = int(np.clip(np.floor((y0 - oy) / res0), 0, data.shape[0]))
        r1 = int(np.clip(np.ceil((y1 - oy) / res0), 0, data.shape[0]))
        data = data[r0:r1, c0:c1]
        ox, oy = ox + c0 * res0, oy + r0 * res0
    res = res0
    if "resolution" in params:
        want = float(params["resolution"])
        step = max(1, int(round(want / res0)))
        data = data[::step, ::step]
        res = res0 * step
    return np.ascontiguousarray(data), (ox, oy), res


def map_reply(gmap, params: dict[str, str]) -> bytes:
    """The bytes a map query gets: PNG (image rows top = north) or raw msgpack tiles."""
    data, origin, res = crop(gmap, params)
    fmt = params.get("format", "png").lower()
    if fmt == "png":
        from agent.mapbuilder.builder.outputs import encode_png

        return encode_png(data[::-1])
    if fmt == "raw":
        if map_channel(params) == GREY:
            raise ValueError("channel grey is a picture: ask for format png, or raw r")
        z = zstandard.ZstdCompressor(level=3)
        return msgpack.packb({"shape": list(data.shape), "origin": list(origin),
                              "resolution": res, "dtype": "uint8",
                              "channel": map_channel(params),
                              "data": z.compress(data.tobytes())}, use_bin_type=True)
    raise ValueError(f"format must be png or raw, got {fmt!r}")


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON values (enum keys by name, named tuples and dataclasses as maps)."""
    if isinstance(x, dict):
        return {str(getattr(k, "name", k)): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, int | float | str | bool) or x is None:
        return x
    if hasattr(x, "_asdict"):
        return jsonable(x._asdict())
    if hasattr(x, "__dataclass_fields__"):
        return jsonable({k: getattr(x, k) for k in x.__dataclass_fields__})
    return str(x)


class Answers:
    """An agent's queryable handlers: ``digest`` (what it holds, resync's definition),
    ``graph`` (JSON; ``?summary=1`` for counts only) and ``map`` (see the module docstring)."""

    def __init__(self, agent: Any) -> None:
        self.agent = agent

    async def digest(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
        """``?compact=1`` for count and hash only; ``?prefix=``: the digest resync compares,
        so users and peers see one definition of it."""
        return await self.agent.resync.digest_handler(key, params)

    async def graph(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes, str]]:
        a = self.agent
        snap = graph_snapshot(a.graph, a.id, a.clock.now(), a.is_master, a.robot_poses)
        snap["sensors_done"] = a.sensors_done
        if params.get("summary", "") in ("1", "true"):
            # counts only: cheap enough to poll without eating the agent's send budget
            snap.pop("nodes")
            snap.pop("edges")
        else:
            snap["stats"] = a.stats()
        return [(key, json.dumps(snap).encode(), ENCODINGS["json"])]

    async def map(self, key: str, params: dict[str, str]) -> list[tuple[str, bytes, str]]:
        g = self.agent.graph
        if not any(sid in g.graph for sid in g.submaps):
            return []  # nothing placed yet: no map to give
        return [(key, map_reply(self.agent.global_map(), params), map_encoding(params))]
