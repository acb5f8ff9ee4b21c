"""The transport's frames (``protocol.frames``): sending several sent messages in one put and
handing a received frame's envelopes to the subscriptions they belong to.

Why: one signature per frame instead of one per envelope (``TransportOptions.frame_linger_s``
says how long a message may wait for company; docs/transport.md, "Frames"). The
:class:`~agent.transport.outbox.Outbox` decides which messages share a frame; this module puts
it, and opens what arrives. A frame is one packet to the fault rules (dropped or delivered
whole) and carries one attachment; its bytes are shared out over its messages' classes and
kinds in the counters, so the traffic figures stay the bytes on the wire.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from agent.transport.budget import MessageClass, QueuedMessage
from agent.transport.wire import (
    UNKNOWN_SENDER,
    bytes_or_none,
    decode_attachment,
    encode_attachment,
    key_kind,
)
from protocol import frames

if TYPE_CHECKING:
    from agent.transport.session import Transport

#: the Zenoh priority of each message class (a frame takes its most urgent message's)
ZENOH_PRIORITY = {
    MessageClass.CONTROL: zenoh.Priority.INTERACTIVE_HIGH,
    MessageClass.POSE: zenoh.Priority.DATA_HIGH,
    MessageClass.GRID: zenoh.Priority.DATA,
}


class Frames:
    """Frames of one transport (``signer()``: the envelope signer now, or None: unsigned)."""

    def __init__(self, transport: Transport,
                 signer: Callable[[], Callable[[bytes], bytes] | None]) -> None:
        self.t = transport
        self.signer = signer
        self.key = transport.prefix + f"frames/{transport.agent_id}"
        self.prefix = transport.prefix + "frames/"

    def put(self, msgs: list[QueuedMessage]) -> int | None:
        """One put for ``msgs`` (already paid for), signed once, compressed where that is
        smaller (``TransportOptions.frame_zstd``); messages that cannot share a frame (another
        sender's envelope: operator input the GCS signs as the operator) go as plain puts.
        Returns the bytes the frame put carried (key, frame, attachment), None when none
        went as one frame."""
        t = self.t
        signer = self.signer()
        try:
            frame = frames.seal(t.agent_id, t.prefix, [(m.key, m.payload) for m in msgs],
                                signer, compress=t.options.frame_zstd)
        except Exception:  # noqa: BLE001 - ValueError: not all ours; never fatal
            ours = [m for m in msgs if self._sealable(m, signer)]
            framed = {id(m) for m in ours} if len(ours) > 1 else set()
            for m in msgs:
                if id(m) not in framed:
                    t._put(m)
            if len(ours) > 1:
                self.put(ours)
            return None
        cls = min(m.cls for m in msgs)  # the most urgent class in it sets the priority
        seq = next(t._seq)
        att = encode_attachment(t.agent_id, cls, seq,
                                t._excluded(f"{self.key}#{seq}", t.clock.now()))
        try:
            t._session.put(self.key, frame, attachment=att, priority=ZENOH_PRIORITY[cls],
                           congestion_control=zenoh.CongestionControl.DROP,
                           express=cls == MessageClass.CONTROL)
        except zenoh.ZError as err:
            t._log_once("put:frame", "put of a frame failed: %s", err)
            return None
        total = len(self.key) + len(frame) + len(att)
        weights = [m.size_bytes for m in msgs]
        left = total
        for i, m in enumerate(msgs):  # the frame's bytes shared out by message size
            share = left if i == len(msgs) - 1 else total * weights[i] // sum(weights)
            left -= share
            c = t._stats.classes[m.cls]
            c.sent_messages += 1
            c.sent_bytes += share
            t._stats.count_kind(key_kind(m.key), share)
        t._stats.frames_sent += 1
        t._stats.framed_messages += len(msgs)
        return total

    def _sealable(self, m: QueuedMessage, signer) -> bool:
        try:
            frames.seal(self.t.agent_id, self.t.prefix, [(m.key, m.payload)], signer)
            return True
        except Exception as err:  # noqa: BLE001 - ValueError: another sender's envelope
            self.t._log_once("frame:seal", "a message sent alone, not in a frame: %r", err)
            return False

    def on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh thread: constant time only
        if sample.kind != zenoh.SampleKind.PUT:
            return
        att = decode_attachment(bytes_or_none(sample.attachment))
        key = str(sample.key_expr)
        if self.t._rx_dropped(att, f"{key}#{att.seq}"):
            return
        self.t._hand_off(self.deliver, key, sample.payload.to_bytes(), att.cls, att.sender)

    def deliver(self, key: str, payload: bytes, cls: MessageClass | None, sender: str) -> None:
        """A frame's envelopes, each to the subscriptions whose key expression covers its key;
        a malformed frame, or one whose sender is not the one its key names, is dropped and
        counted (``rx_bad_frames``). Signatures are the receivers' to check, per envelope."""
        t = self.t
        t._done_pending()
        if t._closed:
            return
        try:
            named, items = frames.open_frame(payload, t.prefix, key)
            if named != key.rsplit("/", 1)[-1]:
                raise ValueError(f"frame of {named!r} on {key!r}")
            targets = [(k, data, zenoh.KeyExpr(k)) for k, data in items]
        except Exception as err:  # noqa: BLE001 - DecodeError, a bad key: all "not a frame"
            t._stats.rx_bad_frames += 1
            t._log_once("frame:bad", "bad frame dropped: %s", err)
            return
        t._stats.frames_received += 1
        if sender != UNKNOWN_SENDER:
            t._report(t.membership.heard(sender, t.clock.now()), True)
        for k, data, ke in targets:
            t._count_received(cls, k, data)
            for sub, handler in t._subs:
                if sub.intersects(ke):
                    t._call(handler, k, data)


__all__ = ["ZENOH_PRIORITY", "Frames"]
