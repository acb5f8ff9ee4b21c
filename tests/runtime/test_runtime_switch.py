"""Operator switches: any constraint can be turned off and on again; the switch is a published,
stored message (``operator/switches/<id>``) that every agent applies, in any order."""

from __future__ import annotations

import numpy as np
import pytest

from agent.mapbuilder.optimizer import SpaOptimizer, SpaOptions
from agent.runtime.codec import apply
from agent.runtime.fleet_graph import FleetGraph, Prior, Relative
from protocol import envelope, keys
from protocol.errors import DecodeError
from protocol.messages import ConstraintSwitch
from protocol.submap import SubmapId

ODO = np.diag([100.0, 100.0, 400.0])
A, B, C = SubmapId("r1", 0), SubmapId("r1", 1), SubmapId("r2", 0)


def graph_with_loop() -> FleetGraph:
    g = FleetGraph()
    g.add_prior(Prior("gps:r1:0", "gps", A, np.zeros(3), np.eye(3) * 100))
    g.add_relative(Relative("odometry:r1:0:r1:1", "odometry", A, B, np.array([4.0, 0, 0]), ODO))
    g.add_prior(Prior("gps:r2:0", "gps", C, np.array([0.0, 3.0, 0.0]), np.eye(3) * 1e-4))
    # a wrong match: says C is 1 m left of B (it is really 4 m back, 3 m up)
    g.add_relative(Relative("match:r1:1:r2:0", "match", B, C, np.array([0.0, 1.0, 0.0]),
                            ODO * 10))
    return g


def test_disable_takes_the_edge_out_and_enable_puts_it_back() -> None:
    g = graph_with_loop()
    opt = SpaOptimizer(SpaOptions())
    opt.optimize(g.graph)
    pulled = g.graph.pose(C).copy()
    assert abs(pulled[0] - 4.0) < 0.5  # the wrong match dominates the weak GPS prior
    v = g.version
    assert g.switch("match:r1:1:r2:0", False, 1)
    assert g.version > v and not g.enabled("match:r1:1:r2:0")
    assert "match:r1:1:r2:0" not in [e[0] for e in g.edge_list()]
    opt.optimize(g.graph)
    np.testing.assert_allclose(g.graph.pose(C)[:2], [0.0, 3.0], atol=0.05)
    assert not g.switch("match:r1:1:r2:0", True, 1)  # same revision: not news
    assert g.switch("match:r1:1:r2:0", True, 2)
    assert "match:r1:1:r2:0" in [e[0] for e in g.edge_list()]
    opt.optimize(g.graph)
    np.testing.assert_allclose(g.graph.pose(C), pulled, atol=0.05)


def test_a_switch_before_its_constraint_applies_when_it_arrives() -> None:
    g = FleetGraph()
    assert g.switch("match:r1:1:r2:0", False, 5)
    g.add_prior(Prior("gps:r1:0", "gps", A, np.zeros(3), np.eye(3)))
    g.add_relative(Relative("match:r1:0:r2:0", "match", A, C, np.array([1.0, 0, 0]), ODO))
    g.add_relative(Relative("match:r1:1:r2:0", "match", B, C, np.array([1.0, 0, 0]), ODO))
    ids = [e[0] for e in g.edge_list()]
    assert ids == ["match:r1:0:r2:0"]
    assert B not in g.graph  # only the disabled edge would have placed it
    assert g.switch("match:r1:1:r2:0", True, 6)
    assert B in g.graph and len(g.edge_list()) == 2


def test_priors_can_be_switched_too() -> None:
    g = FleetGraph()
    g.add_prior(Prior("op-1", "operator", A, np.array([5.0, 5.0, 0.0]), np.eye(3) * 1e4))
    g.add_prior(Prior("gps:r1:0", "gps", A, np.zeros(3), np.eye(3)))
    opt = SpaOptimizer(SpaOptions())
    opt.optimize(g.graph)
    np.testing.assert_allclose(g.graph.pose(A)[:2], [5.0, 5.0], atol=0.01)
    assert g.switch("op-1", False, 1)
    opt.optimize(g.graph)
    np.testing.assert_allclose(g.graph.pose(A)[:2], [0.0, 0.0], atol=0.01)
    assert g.switch("op-1", True, 2)
    opt.optimize(g.graph)
    np.testing.assert_allclose(g.graph.pose(A)[:2], [5.0, 5.0], atol=0.01)


def test_switch_message_round_trip_and_key_agreement() -> None:
    body = ConstraintSwitch(constraint="match:r1:1:r2:0", enabled=False, revision=7, stamp=1.0)
    key = envelope.key_for("f", body)
    assert key == "magicmap/f/operator/switches/match:r1:1:r2:0"
    parsed = keys.parse(key)
    assert parsed.kind is keys.Kind.OPERATOR_SWITCH and keys.build(parsed) == key
    data = envelope.encode(body, sender="gcs", seq=1, stamp=1.0)
    env = envelope.decode(data, key_expr=key)
    assert env.body == body and env.revision == 7
    with pytest.raises(DecodeError) as err:  # filed under another constraint's key
        envelope.decode(data, key_expr="magicmap/f/operator/switches/odometry:r1:0:r1:1")
    assert err.value.reason == "key-mismatch"
    g = graph_with_loop()
    assert apply(g, body) and not g.enabled("match:r1:1:r2:0")
    with pytest.raises(ValueError):
        ConstraintSwitch(constraint="bad/id", enabled=True, revision=0, stamp=0.0)
