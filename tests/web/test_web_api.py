"""The console's operator API against a real agent: 403 without the token, every bad input
refused with a clear error and nothing stored, good actions stored, applied and published."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from agent.mapbuilder.builder.outputs import decode_png
from protocol import keys
from protocol.submap import SubmapId
from tests.support.transport_helpers import declarations_reached, wait_until
from tests.support.web_helpers import TOKEN, auth, console_client

FIX = {"type": "fix", "submap": "r1/1", "pose": [4.2, 0.3, 5.0], "sigma_m": 0.05,
       "sigma_deg": 1.0, "id": "op-fix-1"}


def run(coro):
    return asyncio.run(coro)


def test_actions_without_the_token_are_refused_with_403(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path) as (agent, _console, client, _ts):
            before = agent.store.count()
            for headers in ({}, auth("wrong-token-wrong-token"), {"Authorization": TOKEN}):
                r = await client.post("/api/operator/constraints", json=FIX, headers=headers)
                assert r.status == 403, headers
                assert "token" in (await r.json())["error"]
                r = await client.post("/api/operator/constraints/gps:r1:0/disable",
                                      headers=headers)
                assert r.status == 403
            assert agent.store.count() == before and "op-fix-1" not in agent.graph.priors
            # reads need no token
            r = await client.get("/api/state")
            assert r.status == 200
            assert {n["id"] for n in (await r.json())["graph"]["nodes"]} == {"r1/0", "r1/1"}
    run(go())


BAD = [
    (b"{not json", 400, None),
    (b"[1, 2]", 400, None),
    (json.dumps({**FIX, "type": "teleport"}).encode(), 422, "type"),
    (json.dumps({**FIX, "pose": [1.0, 2.0]}).encode(), 422, "pose"),
    (json.dumps({**FIX, "pose": [1e9, 0.0, 0.0]}).encode(), 422, "pose"),
    (json.dumps({**FIX, "pose": ["1", 0.0, 0.0]}).encode(), 422, "pose"),
    (b'{"type": "fix", "submap": "r1/1", "pose": [NaN, 0, 0]}', 422, "pose"),
    (json.dumps({**FIX, "sigma_m": 0}).encode(), 422, "sigma_m"),
    (json.dumps({**FIX, "colour": "red"}).encode(), 422, "colour"),
    (json.dumps({**FIX, "submap": "r1-1"}).encode(), 422, "submap"),
    (json.dumps({**FIX, "submap": "r9/3"}).encode(), 404, "submap"),
    (json.dumps({**FIX, "id": "a/b"}).encode(), 422, "id"),
    (json.dumps({"type": "between", "from": "r1/0", "to": "r1/0", "z": [1, 0, 0]}).encode(),
     422, "to"),
    (json.dumps({"type": "between", "from": "r1/0", "z": [1, 0, 0]}).encode(), 422, "to"),
    (json.dumps({**FIX, "id": "x" * 20000}).encode(), 413, None),
    (b"[" * 5000 + b"]" * 5000, 400, None),
]


def test_bad_input_gets_a_clear_error_and_changes_nothing(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path) as (agent, _console, client, _ts):
            before = agent.store.count()
            for body, status, field in BAD:
                r = await client.post("/api/operator/constraints", data=body,
                                      headers={**auth(), "Content-Type": "application/json"})
                assert r.status == status, (body[:80], r.status, await r.text())
                if status != 413:
                    err = await r.json()
                    assert err["error"], body[:80]
                    if field:
                        assert err.get("field") == field, (body[:80], err)
            r = await client.post("/api/operator/constraints", data=json.dumps(FIX),
                                  headers={**auth(), "Content-Type": "text/plain"})
            assert r.status == 415
            r = await client.post("/api/operator/constraints/nope/disable", headers=auth())
            assert r.status == 404 and "nope" in (await r.json())["error"]
            r = await client.post("/api/operator/constraints/gps:r1:0/explode", headers=auth())
            assert r.status == 404
            r = await client.get("/api/operator/map.png?channel=x")
            assert r.status == 422 and (await r.json())["field"] == "channel"
            assert agent.store.count() == before
            r = await client.get("/api/state", headers={"Host": "evil.example:8080"})
            assert r.status == 403  # DNS rebinding: another site's name for 127.0.0.1
    run(go())


def test_a_fixed_pose_is_stored_applied_and_published(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path, peers=1) as (agent, _console, client, ts):
            got: list[str] = []
            ts[1].subscribe(keys.fleet_all(agent.fleet), lambda k, _p: got.append(k))
            await declarations_reached(ts[0], ts[1])
            r = await client.post("/api/operator/constraints", json=FIX, headers=auth())
            assert r.status == 201, await r.text()
            out = await r.json()
            key = keys.operator_constraint(agent.fleet, "op-fix-1")
            assert out == {"id": "op-fix-1", "key": key}
            prior = agent.graph.priors["op-fix-1"]
            assert prior.kind == "operator" and prior.node == SubmapId("r1", 1)
            np.testing.assert_allclose(prior.z, [4.2, 0.3, np.deg2rad(5.0)])
            assert agent.store.get(key) is not None
            assert await wait_until(lambda: key in got)
            r = await client.post("/api/operator/constraints", json=FIX, headers=auth())
            assert r.status == 409  # the same id again
    run(go())


def test_disable_and_enable_through_the_api(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path) as (agent, _console, client, _ts):
            rel = {"type": "between", "from": "r1/0", "to": "r1/1", "z": [4.0, 0.0, 0.0],
                   "id": "op-rel"}
            r = await client.post("/api/operator/constraints", json=rel, headers=auth())
            assert r.status == 201
            assert "op-rel" in [e[0] for e in agent.graph.edge_list()]
            r = await client.post("/api/operator/constraints/op-rel/disable", headers=auth())
            assert r.status == 200 and (await r.json())["enabled"] is False
            assert not agent.graph.enabled("op-rel")
            assert "op-rel" not in [e[0] for e in agent.graph.edge_list()]
            assert agent.store.get(keys.operator_switch(agent.fleet, "op-rel")) is not None
            r = await client.post("/api/operator/constraints/op-rel/enable", headers=auth())
            assert r.status == 200 and agent.graph.enabled("op-rel")
            listed = await (await client.get("/api/operator/constraints")).json()
            assert listed["switches"]["op-rel"]["enabled"] is True
            assert [o["id"] for o in listed["operator"]] == ["op-rel"]
    run(go())


def test_map_downloads(tmp_path) -> None:
    async def go():
        async with console_client(tmp_path) as (_agent, _console, client, _ts):
            r = await client.get("/api/operator/map.png?channel=r")
            assert r.status == 200 and r.content_type == "image/png"
            img = decode_png(await r.read())
            assert img.ndim == 2 and img.shape[0] > 50 and (img == 0).any()
            pgm = await (await client.get("/api/operator/map.pgm")).read()
            assert pgm.startswith(b"P5\n")
            yaml = await (await client.get("/api/operator/map.yaml")).text()
            assert "image: map.pgm" in yaml and "resolution: 0.1" in yaml
            w, h = (int(v) for v in pgm.split(b"\n")[2].split())
            assert (h, w) == img.shape
    run(go())


@pytest.mark.parametrize("listen", ["0.0.0.0:8080", "10.1.2.3:80"])
def test_non_loopback_needs_allow_remote(listen) -> None:
    from agent.config import ConfigError, parse_config

    with pytest.raises(ConfigError, match="allow_remote"):
        parse_config({"agent": {"id": "gcs", "role": "gcs"}, "web": {"listen": listen}})
    cfg = parse_config({"agent": {"id": "gcs", "role": "gcs"},
                        "web": {"listen": listen, "allow_remote": True}})
    assert cfg.web.host_port()[1] == int(listen.rsplit(":", 1)[1])
    with pytest.raises(ConfigError, match="HOST:PORT"):
        parse_config({"agent": {"id": "gcs", "role": "gcs"}, "web": {"listen": "8080"}})
