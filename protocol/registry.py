"""The one table of message kinds: for every key kind, what it carries and how it is handled.

A row says which body model travels under the key kind (and so the envelope ``kind`` string),
which key a body is published under (``key``) and which of its fields the key repeats
(``fields``: checked against the key on decode), whether resync exchanges it, whether the
fleet subscription delivers it to the agent, and the name of the step a receiver applies it
with (the agent maps names to functions: ``protocol`` knows nothing of the agent).

Adding a kind: its model (``protocol/messages.py``), its key (``protocol/keys.py``), one row
here, and a test; ``docs/protocol.md`` ("Adding a message kind") walks through it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from protocol import keys
from protocol.digest import Digest
from protocol.keys import Kind, ParsedKey
from protocol.messages import (
    Constraint,
    ConstraintSwitch,
    Lockdown,
    Message,
    RobotPose,
    SubmapGrid,
    SubmapMeta,
)


def _no_checks(parsed: ParsedKey, body: Message) -> list[str]:
    return []


@dataclass(frozen=True, slots=True)
class KindRow:
    """One key kind and everything the fleet does with it."""

    kind: Kind
    #: the body carried under this key kind; None: a key with no message (liveliness, the map
    #: and graph queryables)
    model: type[Message] | None = None
    #: the key a body of this row is published under, in a fleet
    key: Callable[[str, Message], str] | None = None
    #: ``(what, key field, body value)`` for every field the key repeats: decode checks them
    fields: Callable[[ParsedKey, Message], list[tuple[str, object, object]]] | None = None
    #: further agreement checks (problems as sentences)
    checks: Callable[[ParsedKey, Message], list[str]] = _no_checks
    #: when one model has several key kinds: does this body belong under this one?
    owns: Callable[[Message], bool] = lambda body: True
    #: exchanged by resync (the items every agent ends up holding)
    resync: bool = False
    #: delivered by the fleet subscription (decoded, stored, applied); False: queried only
    live: bool = False
    #: the receiver's apply step, by name (None: stored, never applied to the graph)
    apply: str | None = None
    #: what the agent's emitted tally calls a body of this row
    cause: Callable[[Message], str] = lambda body: type(body).__name__
    #: who may publish it, by the name of a rule of ``agent.security.policy`` (``own-robot``,
    #: ``constraint``, ``master``, ``operator``, ``self``); None: nobody (every receiver of a
    #: secured fleet refuses it)
    publisher: str | None = None

    @property
    def envelope_kind(self) -> str | None:
        """The envelope's ``k`` for this row's body."""
        return None if self.model is None else self.model.KIND


def _submap_fields(p: ParsedKey, b: Message) -> list[tuple[str, object, object]]:
    return [("robot", p.robot, b.robot), ("seq", p.seq, b.seq)]  # type: ignore[attr-defined]


def _constraint_checks(p: ParsedKey, b: Message) -> list[str]:
    assert isinstance(b, Constraint)
    if b.kind == "operator":
        return ["operator constraints belong under operator/constraints/"]
    return []


def _digest_checks(p: ParsedKey, b: Message) -> list[str]:
    assert isinstance(b, Digest)
    out = []
    fleet = keys.fleet_prefix(p.fleet)
    if b.prefix and not b.prefix.startswith(fleet):
        out.append(f"digest prefix {b.prefix[:100]!r} is outside fleet {p.fleet!r}")
    stray = next((k for k in b.entries or () if not k.startswith(fleet)), None)
    if stray is not None:
        out.append(f"digest lists {stray[:100]!r}, outside fleet {p.fleet!r}")
    return out


ROWS: tuple[KindRow, ...] = (
    KindRow(Kind.SUBMAP_META, SubmapMeta,
            key=lambda f, b: keys.submap_meta(f, b.robot, b.seq),  # type: ignore[attr-defined]
            fields=_submap_fields, resync=True, live=True, publisher="own-robot"),
    KindRow(Kind.SUBMAP_GRID, SubmapGrid,
            key=lambda f, b: keys.submap_grid(f, b.robot, b.seq),  # type: ignore[attr-defined]
            fields=_submap_fields, resync=True, live=True, apply="submap",
            cause=lambda b: "grid_closed" if b.closed else "grid_open",  # type: ignore[attr-defined]
            publisher="own-robot"),
    KindRow(Kind.CONSTRAINT, Constraint,
            key=lambda f, b: keys.constraint(f, b.frm.robot, b.id),  # type: ignore[attr-defined]
            fields=lambda p, b: [("constraint id", p.id, b.id),  # type: ignore[attr-defined]
                                 ("robot", p.robot, b.frm.robot)],  # type: ignore[attr-defined]
            checks=_constraint_checks,
            owns=lambda b: b.kind != "operator",  # type: ignore[attr-defined]
            resync=True, live=True, apply="constraint",
            cause=lambda b: f"constraint:{b.kind}",  # type: ignore[attr-defined]
            publisher="constraint"),
    KindRow(Kind.OPERATOR_CONSTRAINT, Constraint,
            key=lambda f, b: keys.operator_constraint(f, b.id),  # type: ignore[attr-defined]
            fields=lambda p, b: [("constraint id", p.id, b.id),  # type: ignore[attr-defined]
                                 ("constraint kind", "operator", b.kind)],  # type: ignore[attr-defined]
            owns=lambda b: b.kind == "operator",  # type: ignore[attr-defined]
            resync=True, live=True, apply="constraint",
            cause=lambda b: f"constraint:{b.kind}",  # type: ignore[attr-defined]
            publisher="operator"),
    KindRow(Kind.OPERATOR_SWITCH, ConstraintSwitch,
            key=lambda f, b: keys.operator_switch(f, b.constraint),  # type: ignore[attr-defined]
            fields=lambda p, b: [("constraint id", p.id, b.constraint)],  # type: ignore[attr-defined]
            resync=True, live=True, apply="switch", publisher="operator"),
    KindRow(Kind.ROBOT_POSE, RobotPose,
            key=lambda f, b: keys.robot_pose(f, b.robot),  # type: ignore[attr-defined]
            fields=lambda p, b: [("robot", p.robot, b.robot)],  # type: ignore[attr-defined]
            live=True, publisher="own-robot"),  # ephemeral: never fetched by resync
    KindRow(Kind.LOCKDOWN, Lockdown,
            key=lambda f, b: keys.lockdown(f, b.robot, b.seq),  # type: ignore[attr-defined]
            fields=_submap_fields, resync=True, live=True, apply="lockdown",
            publisher="master"),
    KindRow(Kind.AGENT_DIGEST, Digest,
            key=lambda f, b: keys.agent_digest(f, b.agent),  # type: ignore[attr-defined]
            fields=lambda p, b: [("agent", p.agent, b.agent)],  # type: ignore[attr-defined]
            checks=_digest_checks,  # a queryable's reply, never on the subscription
            publisher="self"),
    KindRow(Kind.AGENT_MAP),
    KindRow(Kind.AGENT_GRAPH),
    KindRow(Kind.AGENT_STATUS),  # the console's figures of an agent (JSON, agent/web/)
    KindRow(Kind.AGENT_LIVELINESS),
)

#: every row by its key kind
BY_KIND: dict[Kind, KindRow] = {r.kind: r for r in ROWS}

#: every body model by its envelope kind
MODELS: dict[str, type[Message]] = {
    r.model.KIND: r.model for r in ROWS if r.model is not None
}

#: the key kinds resync exchanges
RESYNC_KINDS: frozenset[Kind] = frozenset(r.kind for r in ROWS if r.resync)

#: the key kinds the fleet subscription delivers to the agent (the rest are skipped there)
LIVE_KINDS: frozenset[Kind] = frozenset(r.kind for r in ROWS if r.live)

assert set(BY_KIND) == set(Kind), "every key kind needs a row"


def row(kind: Kind) -> KindRow:
    return BY_KIND[kind]


def row_for(body: Message) -> KindRow:
    """The row ``body`` is published under; ``ValueError`` for a body no row carries."""
    for r in ROWS:
        if r.model is type(body) and r.owns(body):
            return r
    raise ValueError(f"no key for {type(body).__name__}")


def key_for(fleet: str, body: Message) -> str:
    """The key ``body`` is published (and stored) under in ``fleet``."""
    r = row_for(body)
    assert r.key is not None
    return r.key(fleet, body)


def disagreements(parsed: ParsedKey, body: Message) -> list[str]:
    """How ``body`` disagrees with the key it arrived on (empty: it belongs there); the key's
    kind must carry ``type(body)`` (see :func:`protocol.envelope.check_key_agrees`)."""
    r = BY_KIND[parsed.kind]
    out = [f"{what} is {in_key!r} in the key but {in_body!r} in the body"
           for what, in_key, in_body in (r.fields(parsed, body) if r.fields else ())
           if in_key != in_body]
    return out + r.checks(parsed, body)


def is_resync_item(key: str) -> bool:
    """Is ``key`` something resync exchanges (a concrete item key of the key-space)?"""
    try:
        return keys.parse(key).kind in RESYNC_KINDS
    except keys.InvalidKey:
        return False


__all__ = ["KindRow", "ROWS", "BY_KIND", "MODELS", "RESYNC_KINDS", "LIVE_KINDS", "row",
           "row_for", "key_for", "disagreements", "is_resync_item"]
