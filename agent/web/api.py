"""The operator's JSON API under ``/api/operator/``: what the page's buttons call, and scripts.

    POST /api/operator/constraints               add a fixed pose or a relative constraint
    POST /api/operator/constraints/{id}/disable  switch any constraint off (every agent)
    POST /api/operator/constraints/{id}/enable   ... and back on
    GET  /api/operator/constraints               operator constraints and switched-off ones
    GET  /api/operator/map.png?channel=rgb|r|g|b the global map as PNG (north up)
    GET  /api/operator/map.pgm, map.yaml         the map for ROS map_server
    GET  /api/state                              everything the page shows, as one JSON

Actions (POST) need the operator's token (``Authorization: Bearer <token>``); without it, or
with a wrong one, they are refused with 403 before the body is read. Bodies are JSON objects
of at most 16 kB; every field is checked (names as key chunks, numbers finite and bounded,
submaps held by this agent) and a bad one is answered 400 / 404 / 422 with ``{"error": ...,
"field": ...}`` naming it. Reads need no token: the console is bound to loopback unless the
config says otherwise.
"""

from __future__ import annotations

import hmac
import json
import time
from typing import Annotated, Any, Literal

import numpy as np
from aiohttp import web
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol import keys
from protocol.submap import SubmapId

MAX_BODY_BYTES = 16 * 1024
MAX_M = 1.0e6
"""Largest coordinate (m) the API takes: fleet frames are UTM minus a datum."""

Coord = Annotated[float, Field(ge=-MAX_M, le=MAX_M, allow_inf_nan=False)]
Degrees = Annotated[float, Field(ge=-360.0, le=360.0, allow_inf_nan=False)]
SubmapText = Annotated[str, Field(min_length=3, max_length=80)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class FixRequest(_Body):
    """Pin ``submap``'s origin at ``pose`` (x, y metres, heading degrees) in the fleet frame."""

    type: Literal["fix"]
    submap: SubmapText
    pose: tuple[Coord, Coord, Degrees]
    sigma_m: Annotated[float, Field(gt=0.0, le=1000.0, allow_inf_nan=False)] = 0.05
    sigma_deg: Annotated[float, Field(gt=0.0, le=180.0, allow_inf_nan=False)] = 1.0
    id: Annotated[str, Field(min_length=1, max_length=64)] | None = None


class BetweenRequest(_Body):
    """``to``'s origin seen from ``frm``'s: ``z`` = x, y metres, heading degrees."""

    type: Literal["between"]
    frm: SubmapText = Field(alias="from")
    to: SubmapText
    z: tuple[Coord, Coord, Degrees]
    sigma_m: Annotated[float, Field(gt=0.0, le=1000.0, allow_inf_nan=False)] = 0.05
    sigma_deg: Annotated[float, Field(gt=0.0, le=180.0, allow_inf_nan=False)] = 1.0
    id: Annotated[str, Field(min_length=1, max_length=64)] | None = None


class ApiError(web.HTTPException):
    """An error answered as ``{"error": ..., "field": ...}`` JSON."""

    def __init__(self, status: int, error: str, field: str | None = None) -> None:
        self.status_code = status
        body = {"error": error, **({"field": field} if field else {})}
        super().__init__(text=json.dumps(body), content_type="application/json")


def check_token(request: web.Request, token: str) -> None:
    """403 unless the request carries the operator's token."""
    given = request.headers.get("Authorization", "")
    scheme, _, value = given.partition(" ")
    if scheme.lower() != "bearer" or not value:
        raise ApiError(403, "this action needs the operator's token "
                            "(header 'Authorization: Bearer <token>')")
    if not hmac.compare_digest(value.strip().encode(), token.encode()):
        raise ApiError(403, "wrong operator token")


async def read_json(request: web.Request) -> dict[str, Any]:
    if request.content_length is not None and request.content_length > MAX_BODY_BYTES:
        raise ApiError(413, f"body of {request.content_length} bytes; at most {MAX_BODY_BYTES}")
    if request.content_type != "application/json":
        raise ApiError(415, f"body must be application/json, got {request.content_type!r}")
    raw = await request.content.read(MAX_BODY_BYTES + 1)
    if len(raw) > MAX_BODY_BYTES:
        raise ApiError(413, f"body is more than {MAX_BODY_BYTES} bytes")
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ApiError(400, f"body is not JSON: {err}") from None
    except RecursionError:
        raise ApiError(400, "body is nested too deeply") from None
    if not isinstance(data, dict):
        raise ApiError(400, "body must be a JSON object")
    return data


def _validation(err: ValidationError) -> ApiError:
    e = err.errors()[0]
    where = ".".join(str(p) for p in e["loc"]) or None  # e.g. pose.2
    field = str(e["loc"][0]) if e["loc"] else None
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == "extra_forbidden":
        msg = "unknown field"
    elif e["type"] == "missing":
        msg = "required field is missing"
    given = e.get("input")
    if e["type"] not in ("missing", "extra_forbidden") and isinstance(given, int | float | str):
        msg += f" (got {str(given)[:40]!r})"
    return ApiError(422, f"{where}: {msg}" if where else msg, field)


def parse_request(data: dict[str, Any]) -> FixRequest | BetweenRequest:
    kind = data.get("type")
    model = {"fix": FixRequest, "between": BetweenRequest}.get(kind)  # type: ignore[arg-type]
    if model is None:
        raise ApiError(422, f"type must be 'fix' or 'between', got {kind!r}", "type")
    try:  # JSON mode: arrays for tuples, and no string-to-number coercion (strict)
        return model.model_validate_json(json.dumps(data))
    except ValidationError as err:
        raise _validation(err) from None


def submap_of(text: str, field: str, graph) -> SubmapId:
    """``ROBOT/SEQ`` of a submap this agent holds, or 422 / 404."""
    from gcs_master.operator import parse_submap

    try:
        sid = parse_submap(text)
    except ValueError as err:
        raise ApiError(422, f"{field}: {err}", field) from None
    if sid not in graph.graph:
        raise ApiError(404, f"{field}: submap {text} is not placed in this agent's graph", field)
    return sid


def build_constraint(req: FixRequest | BetweenRequest, graph, stamp: float):
    """The operator ``Constraint`` for a validated request."""
    from gcs_master.operator import (
        fixed_pose_constraint,
        information,
        new_id,
        relative_constraint,
    )

    cid = req.id or new_id()
    try:
        keys.check_name(cid, "constraint id")
    except keys.InvalidKey as err:
        raise ApiError(422, f"id: {err}", "id") from None
    if cid in graph.relatives or cid in graph.priors:
        raise ApiError(409, f"id: constraint {cid} exists already", "id")
    info = information(req.sigma_m, req.sigma_deg)
    if isinstance(req, FixRequest):
        sid = submap_of(req.submap, "submap", graph)
        x, y, deg = req.pose
        return fixed_pose_constraint(sid, np.array([x, y, np.deg2rad(deg)]), info, stamp, cid)
    a = submap_of(req.frm, "from", graph)
    b = submap_of(req.to, "to", graph)
    if a == b:
        raise ApiError(422, "to: a constraint joins two different submaps", "to")
    x, y, deg = req.z
    return relative_constraint(a, b, np.array([x, y, np.deg2rad(deg)]), info, stamp, cid)


def switch_message(graph, cid: str, enabled: bool):
    """The ``ConstraintSwitch`` for constraint ``cid`` held by this agent, or 404."""
    from protocol.messages import ConstraintSwitch

    try:
        keys.check_name(cid, "constraint id", keys.MAX_ID_LEN)
    except keys.InvalidKey as err:
        raise ApiError(422, f"id: {err}", "id") from None
    if cid not in graph.relatives and cid not in graph.priors:
        raise ApiError(404, f"no constraint {cid} in this agent's graph", "id")
    held = graph.switches.get(cid, (True, -1))[1]
    revision = max(held + 1, time.time_ns() // 1_000_000)  # two consoles: the later wins
    return ConstraintSwitch(constraint=cid, enabled=enabled, revision=revision,
                            stamp=time.time())
