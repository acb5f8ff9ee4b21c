"""Who may publish what: the fleet's authorisation rule, a pure function of (role, sender, key,
body).

=========================================  =================================================
key (``magicmap/<fleet>/...``)             allowed sender
=========================================  =================================================
``robots/<r>/submaps/<seq>/meta|grid``     robot ``r`` itself
``robots/<r>/pose``                        robot ``r`` itself
``robots/<r>/constraints/<id>`` (match)    any member; the body's ``origin`` is the sender
``robots/<r>/constraints/<id>`` (other)    robot ``r`` itself (its odometry and GPS)
``master/lockdowns/<r>/<seq>``             a ``master``
``operator/constraints/<id>``              an ``operator``, or a ``master`` (the GCS's
                                           console, agent/web/, signs as its agent)
``operator/switches/<constraint id>``      the same
``agents/<a>/digest``                      agent ``a`` itself (a resync digest reply)
anything else                              nobody
=========================================  =================================================

:func:`authorise` returns None when allowed, else the reason in words; the caller drops the
envelope and counts it as ``unauthorised``. The sender is already known to be an active roster
member whose signature verified (``agent.security.signing``).
"""

from __future__ import annotations

from protocol.keys import Kind, ParsedKey
from protocol.messages import Constraint, Message

_OWN_ROBOT = {Kind.SUBMAP_META: "submaps", Kind.SUBMAP_GRID: "submaps",
              Kind.ROBOT_POSE: "pose"}


def authorise(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    """None if ``sender`` (with roster ``role``) may publish ``body`` under ``key``; else why
    not."""
    kind = key.kind
    if kind in _OWN_ROBOT:
        if role != "robot" or key.robot != sender:
            return f"{role} {sender!r} may not publish robot {key.robot!r}'s {_OWN_ROBOT[kind]}"
        return None
    if kind is Kind.CONSTRAINT:
        if not isinstance(body, Constraint):
            return "a constraint key carries no constraint"
        if body.origin != sender:
            return f"constraint made by {body.origin!r} sent by {sender!r}"
        if body.kind == "match":
            return None
        if role != "robot" or key.robot != sender:
            return (f"{role} {sender!r} may not publish robot {key.robot!r}'s {body.kind} "
                    "constraints")
        return None
    if kind is Kind.LOCKDOWN:
        return None if role == "master" else f"{role} {sender!r} is not a master: no lockdowns"
    if kind in (Kind.OPERATOR_CONSTRAINT, Kind.OPERATOR_SWITCH):
        # a master may already fix any submap's pose (lockdowns): operator input from the
        # GCS's console, signed by the GCS, widens nothing
        return (None if role in ("operator", "master")
                else f"{role} {sender!r} is neither an operator nor a master: no operator input")
    if kind is Kind.AGENT_DIGEST:
        return None if key.agent == sender else f"{sender!r} may not answer for {key.agent!r}"
    return f"nobody publishes on {kind.value} keys"


__all__ = ["authorise"]
