"""The agent's network layer: one Zenoh session, a send budget, fault rules, membership.

``Transport`` is what the runtime uses; ``budget`` (token bucket, priority queue) and ``stats``
are pure and usable on their own. See ``docs/transport.md``.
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
