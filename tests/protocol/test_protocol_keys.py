"""Key-space: every builder round-trips through the parser; bad names and keys are refused."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.keys import InvalidKey, Kind

names = st.text(alphabet="abcXYZ019_-.:", min_size=1, max_size=keys.MAX_NAME_LEN)
ids = st.text(alphabet="abcXYZ019_-.:", min_size=1, max_size=keys.MAX_ID_LEN)
seqs = st.integers(min_value=0, max_value=keys.MAX_SEQ)


@settings(max_examples=300, deadline=None)
@given(fleet=names, robot=names, seq=seqs, cid=ids, agent=names)
def test_every_builder_round_trips(fleet, robot, seq, cid, agent):
    built = {
        keys.submap_meta(fleet, robot, seq): (Kind.SUBMAP_META, dict(robot=robot, seq=seq)),
        keys.submap_grid(fleet, robot, seq): (Kind.SUBMAP_GRID, dict(robot=robot, seq=seq)),
        keys.constraint(fleet, robot, cid): (Kind.CONSTRAINT, dict(robot=robot, id=cid)),
        keys.robot_pose(fleet, robot): (Kind.ROBOT_POSE, dict(robot=robot)),
        keys.lockdown(fleet, robot, seq): (Kind.LOCKDOWN, dict(robot=robot, seq=seq)),
        keys.operator_constraint(fleet, cid): (Kind.OPERATOR_CONSTRAINT, dict(id=cid)),
        keys.agent_liveliness(fleet, agent): (Kind.AGENT_LIVELINESS, dict(agent=agent)),
        keys.agent_map(fleet, agent): (Kind.AGENT_MAP, dict(agent=agent)),
        keys.agent_graph(fleet, agent): (Kind.AGENT_GRAPH, dict(agent=agent)),
        keys.agent_digest(fleet, agent): (Kind.AGENT_DIGEST, dict(agent=agent)),
    }
    for key, (kind, fields) in built.items():
        parsed = keys.parse(key)
        assert parsed.kind is kind and parsed.fleet == fleet
        for name, value in fields.items():
            assert getattr(parsed, name) == value
        assert parsed.build() == key
        assert keys.matches(keys.fleet_all(fleet), key)


def test_layout_is_the_design_key_space():
    assert keys.submap_grid("f", "r1", 7) == "magicmap/f/robots/r1/submaps/7/grid"
    assert keys.submap_meta("f", "r1", 0) == "magicmap/f/robots/r1/submaps/0/meta"
    assert keys.constraint("f", "r1", "c1") == "magicmap/f/robots/r1/constraints/c1"
    assert keys.robot_pose("f", "r1") == "magicmap/f/robots/r1/pose"
    assert keys.lockdown("f", "r2", 3) == "magicmap/f/master/lockdowns/r2/3"
    assert keys.operator_constraint("f", "op7") == "magicmap/f/operator/constraints/op7"
    assert keys.agent_liveliness("f", "gcs") == "magicmap/f/agents/gcs"
    assert keys.agent_digest("f", "gcs") == "magicmap/f/agents/gcs/digest"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a?b", "#", "@adm", "a b", "é",
                                 "x" * (keys.MAX_NAME_LEN + 1), 3, None])
def test_bad_names_are_refused(bad):
    with pytest.raises(InvalidKey):
        keys.submap_grid("f", bad, 1)
    with pytest.raises(InvalidKey):
        keys.robot_pose(bad, "r1")


@pytest.mark.parametrize("bad", [-1, keys.MAX_SEQ + 1, True, 1.0, "3"])
def test_bad_seqs_are_refused(bad):
    with pytest.raises(InvalidKey):
        keys.submap_meta("f", "r1", bad)


@pytest.mark.parametrize("bad", [
    "", "magicmap", "magicmap/f", "other/f/robots/r1/pose", "magicmap/f/robots/r1",
    "magicmap/f/robots/r1/submaps/01/grid", "magicmap/f/robots/r1/submaps/-1/grid",
    "magicmap/f/robots/r1/submaps/x/grid", "magicmap/f/robots/r1/submaps/1/cells",
    "magicmap/f/robots/r1/pose/extra", "magicmap/f/robots//pose", "magicmap/f/robots/*/pose",
    "magicmap/f/robots/**", "magicmap/f/master/lockdowns/r1", "magicmap/f/agents/a/secret",
    "magicmap/f/robots/r1/submaps/99999999999/grid", "magicmap/f/agents/a/map/",
    "magicmap/f/" + "a/" * 300,
])
def test_bad_keys_are_refused(bad):
    with pytest.raises(InvalidKey):
        keys.parse(bad)


def test_subscription_patterns_select_what_they_name():
    grid = keys.submap_grid("f", "r1", 4)
    meta = keys.submap_meta("f", "r1", 4)
    pose = keys.robot_pose("f", "r2")
    lock = keys.lockdown("f", "r1", 4)
    live = keys.agent_liveliness("f", "r1")
    digest = keys.agent_digest("f", "r1")
    assert keys.matches(keys.submap_grid_all("f"), grid)
    assert not keys.matches(keys.submap_grid_all("f"), meta)
    assert keys.matches(keys.submaps_all("f", "r1"), meta)
    assert not keys.matches(keys.submaps_all("f", "r2"), meta)
    assert keys.matches(keys.robot_all("f"), pose)
    assert not keys.matches(keys.robot_all("f"), lock)
    assert keys.matches(keys.lockdown_all("f"), lock)
    assert keys.matches(keys.agent_liveliness_all("f"), live)
    assert not keys.matches(keys.agent_liveliness_all("f"), digest)
    assert keys.matches(keys.agent_digest_all("f"), digest)
    assert not keys.matches(keys.fleet_all("g"), grid)
    assert keys.matches("magicmap/**/grid", grid)
    assert keys.matches("**", grid)


def test_prefixes_stop_at_a_chunk_boundary():
    assert keys.submap_grid("f", "r10", 1).startswith(keys.robot_prefix("f", "r10"))
    assert not keys.submap_grid("f", "r10", 1).startswith(keys.robot_prefix("f", "r1"))


def _patterns(fleet: str, robot: str) -> list[str]:
    return [
        keys.fleet_all(fleet), keys.robot_all(fleet), keys.robot_all(fleet, robot),
        keys.submap_meta_all(fleet), keys.submap_grid_all(fleet, robot), keys.submaps_all(fleet),
        keys.constraint_all(fleet), keys.constraint_all(fleet, robot), keys.robot_pose_all(fleet),
        keys.lockdown_all(fleet), keys.lockdown_all(fleet, robot),
        keys.operator_constraint_all(fleet), keys.agent_liveliness_all(fleet),
        keys.agent_digest_all(fleet), "magicmap/**/grid", "**/pose",
    ]


@settings(max_examples=150, deadline=None)
@given(fleet=names, robot=names, other=names, seq=seqs, cid=ids)
def test_zenoh_accepts_every_key_and_agrees_on_matching(fleet, robot, other, seq, cid):
    """The real Zenoh key-expression engine accepts what we build, and ``keys.matches`` selects
    exactly what Zenoh's subscriptions would deliver."""
    concrete = [
        keys.submap_meta(fleet, robot, seq), keys.submap_grid(fleet, other, seq),
        keys.constraint(fleet, robot, cid), keys.robot_pose(fleet, other),
        keys.lockdown(fleet, robot, seq), keys.operator_constraint(fleet, cid),
        keys.agent_liveliness(fleet, robot), keys.agent_digest(fleet, other),
    ]
    for pattern in _patterns(fleet, robot):
        zp = zenoh.KeyExpr(pattern)
        for key in concrete:
            assert str(zenoh.KeyExpr(key)) == key  # already canonical
            assert keys.matches(pattern, key) == zp.intersects(zenoh.KeyExpr(key)), (pattern, key)


def test_decode_takes_a_zenoh_key_expr():
    from protocol import decode, encode
    from protocol.examples import example_keyed

    key, msg = example_keyed("f")[0]
    assert decode(encode(msg, "r1", 1, 0.0), zenoh.KeyExpr(key)).key_expr == key
