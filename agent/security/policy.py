"""Who may publish what: the fleet's authorisation rule, a pure function of (role, sender, key,
body).

Every key kind names its rule in the message registry (``protocol.registry``, column
``publisher``); a kind without one is published by nobody. The rules:

=============  ==========================================  ===================================
rule           keys (``magicmap/<fleet>/...``)             allowed sender
=============  ==========================================  ===================================
``own-robot``  ``robots/<r>/submaps/<seq>/meta|grid``,     robot ``r`` itself
               ``robots/<r>/pose``
``constraint`` ``robots/<r>/constraints/<id>``             match: any member, the body's
                                                           ``origin`` being the sender; other
                                                           kinds (odometry, GPS): robot ``r``
``master``     ``master/lockdowns/<r>/<seq>``              a ``master``
``operator``   ``operator/constraints/<id>``,              an ``operator``
               ``operator/switches/<constraint id>``
``self``       ``agents/<a>/digest``                       agent ``a`` itself (a digest reply)
=============  ==========================================  ===================================

:func:`authorise` returns None when allowed, else the reason in words; the caller drops the
envelope and counts it as ``unauthorised``. The sender is already known to be a roster member
whose signature verified (``agent.security.signing``).
"""

from __future__ import annotations

from collections.abc import Callable

from protocol import registry
from protocol.keys import ParsedKey
from protocol.messages import Constraint, Message


def _own_robot(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    if role != "robot" or key.robot != sender:
        return f"{role} {sender!r} may not publish robot {key.robot!r}'s {key.kind.value}"
    return None


def _constraint(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    if not isinstance(body, Constraint):
        return "a constraint key carries no constraint"
    if body.origin != sender:
        return f"constraint made by {body.origin!r} sent by {sender!r}"
    if body.kind == "match":
        return None
    if role != "robot" or key.robot != sender:
        return f"{role} {sender!r} may not publish robot {key.robot!r}'s {body.kind} constraints"
    return None


def _master(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    return None if role == "master" else f"{role} {sender!r} is not a master: no lockdowns"


def _operator(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    return (None if role == "operator"
            else f"{role} {sender!r} is not an operator: no operator input")


def _self(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    return None if key.agent == sender else f"{sender!r} may not answer for {key.agent!r}"


RULES: dict[str, Callable[[str, str, ParsedKey, Message], str | None]] = {
    "own-robot": _own_robot, "constraint": _constraint, "master": _master,
    "operator": _operator, "self": _self,
}


def authorise(role: str, sender: str, key: ParsedKey, body: Message) -> str | None:
    """None if ``sender`` (with roster ``role``) may publish ``body`` under ``key``; else why
    not."""
    rule = registry.row(key.kind).publisher
    if rule is None:
        return f"nobody publishes on {key.kind.value} keys"
    return RULES[rule](role, sender, key, body)


__all__ = ["RULES", "authorise"]
