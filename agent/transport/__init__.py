"""The agent's network layer, one room: the session (``session``), its send budget
(``budget``, ``outbox``), queries, membership, fault rules (``faults``) and resync (``resync``
plans and fetches catch-up). ``Transport`` is what the runtime uses; ``budget``, ``faults``,
``membership`` and ``stats`` are pure and usable on their own. See ``docs/transport.md``.
"""

from agent.transport.budget import MessageClass, SendQueue, TokenBucket
from agent.transport.options import TransportOptions
from agent.transport.session import Transport, TransportError
from agent.transport.stats import TransportStats

__all__ = [
    "MessageClass",
    "SendQueue",
    "TokenBucket",
    "Transport",
    "TransportError",
    "TransportOptions",
    "TransportStats",
]
