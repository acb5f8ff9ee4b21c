"""The registry of message kinds: one row per key kind, and every table reads it."""

from __future__ import annotations

import pytest

from agent.runtime.codec import APPLY_STEPS
from agent.transport.resync import is_item
from protocol import decode, encode, keys, registry
from protocol.digest import Digest
from protocol.errors import DecodeError
from protocol.examples import example_keyed, example_messages
from protocol.keys import Kind
from protocol.messages import Constraint, RobotPose


def test_every_key_kind_has_exactly_one_row():
    assert [r.kind for r in registry.ROWS] == list(dict.fromkeys(r.kind for r in registry.ROWS))
    assert set(registry.BY_KIND) == set(Kind)


def test_every_example_round_trips_under_its_row():
    seen = set()
    for key, msg in example_keyed("f"):
        row = registry.row_for(msg)
        seen.add(row.kind)
        assert keys.parse(key).kind is row.kind
        assert row.envelope_kind == msg.KIND
        env = decode(encode(msg, "r1", 1, 0.0), key)  # the key agrees with the body
        assert env.body == msg and registry.MODELS[env.kind] is type(msg)
    assert seen == {r.kind for r in registry.ROWS if r.model is not None}


def test_columns_say_what_resync_and_the_subscription_take():
    assert registry.RESYNC_KINDS == {Kind.SUBMAP_META, Kind.SUBMAP_GRID, Kind.CONSTRAINT,
                                     Kind.OPERATOR_CONSTRAINT, Kind.OPERATOR_SWITCH,
                                     Kind.LOCKDOWN}
    assert registry.LIVE_KINDS == registry.RESYNC_KINDS | {Kind.ROBOT_POSE}
    for key, msg in example_keyed("f"):
        assert is_item(key) == (registry.row_for(msg).kind in registry.RESYNC_KINDS)
    assert not is_item("magicmap/f/robots/r1/pose") and not is_item("not a key")


def test_every_apply_step_is_one_the_agent_knows():
    steps = {r.apply for r in registry.ROWS} - {None}
    assert steps == set(APPLY_STEPS)


def test_emitted_causes_name_what_was_produced():
    causes = sorted({registry.row_for(m).cause(m) for m in example_messages()})
    assert causes == ["ConstraintSwitch", "Digest", "Lockdown", "RobotPose", "SubmapMeta",
                      "constraint:gps", "constraint:match", "constraint:odometry",
                      "constraint:operator", "grid_closed"]


def test_a_body_under_another_rows_key_is_a_key_mismatch():
    msgs = {type(m): m for m in example_messages("f")}
    pose, digest = msgs[RobotPose], msgs[Digest]
    with pytest.raises(DecodeError, match="robot_pose key cannot carry a Digest"):
        decode(encode(digest, "r1", 1, 0.0), registry.key_for("f", pose))
    operator = next(m for m in example_messages("f")
                    if isinstance(m, Constraint) and m.kind == "operator")
    wrong = keys.constraint("f", operator.frm.robot, operator.id)
    with pytest.raises(DecodeError, match="operator constraints belong under"):
        decode(encode(operator, "r1", 1, 0.0), wrong)
    with pytest.raises(ValueError, match="no key for"):
        registry.row_for(operator.frm)  # type: ignore[arg-type]
