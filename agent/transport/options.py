"""How a transport reaches the fleet and what it may send (docs/transport.md, "Options")."""

from __future__ import annotations

import json
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

#: wall seconds a client-mode session waits at start for one of its routers to answer
CLIENT_CONNECT_TIMEOUT_S = 30.0


class TransportOptions(BaseModel):
    """How the session reaches the fleet and what it may send.

    Defaults: peer mode with multicast scouting, as on a robot LAN. Tests and single-host fleets
    give explicit ``tcp/127.0.0.1:<port>`` endpoints and turn scouting off so that runs side by
    side never find each other.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    budget_bps: float | None = Field(default=10_000.0, gt=0)
    """Send budget in bits per second of clock time; None = unlimited."""
    burst_bits: float | None = Field(default=None, gt=0)
    shared_link: bool = False
    """A published message costs one copy per reachable member (``budget.shared_link``)."""
    """Bucket depth; None = two seconds of budget (at least 8 kbit). A larger message still goes
    whole: while it is next in line the bucket saves up to its size."""
    max_queue_per_class: int = Field(default=10_000, gt=0)
    max_queue_bytes_per_class: int = Field(default=64 * 1024 * 1024, gt=0)
    hold_when_alone: bool = True
    """While no other agent is reachable, keep what is queued (newer revisions still replacing
    older ones) instead of sending it into the void; it goes out, once, when a peer appears.
    A robot back from a dropout thus delivers its outage's work to every peer with one put per
    item rather than one resync reply per peer."""
    max_pending_rx: int = Field(default=10_000, gt=0)
    """Samples handed to the loop but not yet handled; beyond this they are dropped, counted."""
    membership_poll_s: float = Field(default=0.05, gt=0)
    """Wall seconds between re-evaluations of fault rules for membership changes (only with
    fault rules; at a 3x clock 0.2 s of wall was 0.6 s of robot time before a return was
    noticed)."""
    max_reply_wait_s: float = Field(default=30.0, gt=0)
    """Wall seconds a budgeted reply may wait for its tokens, at most (less when the query says
    its asker waits less, ``wait=``): past that nobody reads it, and it is dropped unpaid."""
    max_wait_s: float = Field(default=0.25, gt=0)
    """Longest wall sleep of the sender before it re-reads clock and fault rules."""
    tx_queue_batches: int = Field(default=16, ge=1, le=16)
    """Zenoh link queue depth (batches) for the priorities we use (Zenoh's default: 2)."""
    drop_wait_ms: float = Field(default=50.0, gt=0, le=1000)
    """How long a put may wait for room in a full link queue before Zenoh drops it (Zenoh's
    default, 1 ms, lost most of a burst of large grids on a loaded 2-core machine)."""
    lease_s: float = Field(default=10.0, ge=0.5, le=3600)
    """Zenoh link lease (wall seconds): a link silent this long is closed and the peer's
    liveliness token withdrawn. Zenoh's default is 10 s; a shorter lease notices a real
    outage (and so the return that follows it) sooner, for keep-alives every lease / 4."""
    shared_memory: bool = True
    """Zenoh's shared-memory transport between processes of one host (``[zenoh]``)."""
    rejoin_gap_s: float | None = Field(default=10.0, gt=0)
    """Clock seconds: a member not heard from for this long and then heard again is reported
    to the membership callbacks as (re)joining, so resync starts at once after an outage too
    short for the lease to notice (or one the link layer hid). None turns this off.
    (A whole fleet that falls silent, robots parked and nothing to send, also reads as an
    outage on the first sample after it: one digest round with each member, a summary each.)"""

    frame_linger_s: float = Field(default=0.0, ge=0, le=10)
    """Clock seconds a sent message may wait for others of this agent to share one Zenoh put
    (a frame, ``protocol.frames``: one signature for all, where each would carry its own);
    0 puts each message alone. A frame goes when the first message in it has waited this
    long, or it holds ``frame_max_messages`` or ``frame_max_bytes``; a message alone goes as
    a plain put."""
    frame_zstd: bool = True
    """Compress each frame with zstd where that makes it smaller (``protocol.frames``); the
    budget is charged the frame's bytes on the wire, not its messages' sizes alone."""
    frame_max_messages: int = Field(default=32, ge=2, le=32)
    frame_max_bytes: int = Field(default=64 * 1024, ge=1024, le=1024 * 1024)

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return check_endpoints(v, "tcp/127.0.0.1:7447")

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        # The budget already paces what we send; Zenoh's queue only has to absorb a burst.
        queue = "transport/link/tx/queue"
        for prio in ("interactive_high", "data_high", "data"):
            conf.insert_json5(f"{queue}/size/{prio}", str(self.tx_queue_batches))
        conf.insert_json5(f"{queue}/congestion_control/drop/wait_before_drop",
                          str(int(self.drop_wait_ms * 1000)))
        conf.insert_json5("transport/link/tx/lease", str(int(round(self.lease_s * 1000))))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.mode == "client":
            # a client needs its router: wait for one at start (a router and its site's agents
            # coming up together) and retry it soon after losing it
            conf.insert_json5("connect/timeout_ms", str(int(CLIENT_CONNECT_TIMEOUT_S * 1000)))
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 500, "period_max_ms": 2000, "period_increase_factor": 2}))
        return conf


def check_endpoints(v: list[str], example: str) -> list[str]:
    """``v`` unchanged if every item looks like a Zenoh locator (``proto/address``, no
    whitespace); else ValueError naming the first bad one, with ``example`` as a hint."""
    for i, ep in enumerate(v):
        if "/" not in ep or any(ch.isspace() for ch in ep):
            raise ValueError(f"endpoint [{i}] {ep!r} is not a locator like {example}")
    return v
