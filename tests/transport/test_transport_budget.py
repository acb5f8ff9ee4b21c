"""The token bucket and the priority queue on their own (pure: no Zenoh, explicit times), and
the outbox charging a frame its bytes on the wire."""

from __future__ import annotations

import asyncio
import math

import pytest

from agent.clock import RealClock
from agent.transport.budget import MessageClass, QueuedMessage, SendQueue, TokenBucket
from agent.transport.options import TransportOptions
from agent.transport.outbox import Outbox
from agent.transport.stats import TransportStats


def test_bucket_refills_at_rate_up_to_its_depth():
    b = TokenBucket(1000.0, 2000.0, now=0.0)
    assert b.wait_time(2000, 0.0) == 0.0
    b.consume(2000, 0.0)
    assert math.isclose(b.wait_time(500, 0.0), 0.5)
    assert math.isclose(b.tokens(0.25), 250.0)
    assert b.tokens(100.0) == 2000.0  # never more than the depth after idling
    assert b.tokens(50.0) == 2000.0  # a clock going backwards mints nothing


def test_oversized_message_saves_up_then_leaves_no_debt():
    b = TokenBucket(1000.0, 2000.0, now=0.0)
    # 5000 bits needs the bucket to save up beyond its depth: 3 s more.
    assert math.isclose(b.wait_time(5000, 0.0), 3.0)
    assert math.isclose(b.wait_time(5000, 2.0), 1.0)  # asking again loses nothing
    assert b.wait_time(5000, 3.0) == 0.0
    b.consume(5000, 3.0)
    assert math.isclose(b.tokens(3.0), 0.0)
    # A small control message right after waits only for its own bits.
    assert math.isclose(b.wait_time(100, 3.0), 0.1)


def test_rate_change_credits_elapsed_time_at_the_old_rate():
    b = TokenBucket(1000.0, 10_000.0, now=0.0)
    b.consume(10_000, 0.0)
    b.set_rate(100.0, 2.0)  # 2 s at 1000 bit/s = 2000 bits
    assert math.isclose(b.tokens(2.0), 2000.0)
    assert math.isclose(b.tokens(3.0), 2100.0)
    unlimited = TokenBucket(None, 1000.0, now=0.0)
    unlimited.consume(10**9, 0.0)
    assert unlimited.wait_time(10**9, 0.0) == 0.0


@pytest.mark.parametrize("rate", [0.0, -5.0, math.nan, math.inf])
def test_bad_rates_are_refused(rate):
    with pytest.raises(ValueError, match="rate"):
        TokenBucket(rate, 1000.0, now=0.0)
    with pytest.raises(ValueError, match="capacity"):
        TokenBucket(1000.0, 0.0, now=0.0)


def _m(key: str, cls: MessageClass, payload: bytes = b"x") -> QueuedMessage:
    return QueuedMessage(key, payload, cls)


def test_queue_orders_by_class_then_age_and_replaces_in_place():
    q = SendQueue()
    q.push(_m("g/1", MessageClass.GRID, b"old"))
    q.push(_m("g/2", MessageClass.GRID))
    q.push(_m("p", MessageClass.POSE))
    q.push(_m("c/1", MessageClass.CONTROL))
    r = q.push(_m("g/1", MessageClass.GRID, b"new"))
    assert r.replaced and len(q) == 4
    q.push(_m("c/1", MessageClass.CONTROL), replace=False)  # kept twice when asked
    order = [(m.key, m.payload) for m in iter(q.pop, None)]
    assert order == [("c/1", b"x"), ("c/1", b"x"), ("p", b"x"), ("g/1", b"new"), ("g/2", b"x")]


def test_queue_evicts_the_oldest_when_a_class_is_full():
    q = SendQueue(max_per_class=2)
    q.push(_m("g/1", MessageClass.GRID))
    q.push(_m("g/2", MessageClass.GRID))
    r = q.push(_m("g/3", MessageClass.GRID))
    assert [m.key for m in r.evicted] == ["g/1"]
    assert q.push(_m("c", MessageClass.CONTROL)).evicted == []  # other classes unaffected
    assert q.depth(MessageClass.GRID) == 2 and q.queued_bytes(MessageClass.GRID) == 2 * 4
    # A byte cap evicts the oldest until the class fits (never the message just queued).
    small = SendQueue(max_bytes_per_class=100)
    small.push(_m("g/1", MessageClass.GRID, b"a" * 40))
    small.push(_m("g/2", MessageClass.GRID, b"b" * 40))
    r = small.push(_m("g/3", MessageClass.GRID, b"c" * 40))
    assert [m.key for m in r.evicted] == ["g/1"] and small.queued_bytes(MessageClass.GRID) == 86
    r = small.push(_m("g/4", MessageClass.GRID, b"d" * 500))
    assert [m.key for m in r.evicted] == ["g/2", "g/3"] and small.depth() == 1


def test_reservations_wait_in_line_and_can_pass_held_messages():
    q = SendQueue()
    q.push(_m("g/1", MessageClass.GRID))
    q.push(QueuedMessage("", b"", MessageClass.GRID, reservation=7, reserved_bytes=100))
    q.push(_m("c/1", MessageClass.CONTROL))
    assert q.peek().key == "c/1"
    assert q.pop().key == "c/1" and q.pop().key == "g/1"  # FIFO within GRID
    assert q.peek().reservation == 7 and len(q) == 0 and q.reservations() == 1
    q.push(_m("g/2", MessageClass.GRID))
    assert q.peek().reservation == 7  # older than g/2
    assert q.pop(reservations_only=True).reservation == 7
    assert q.peek(reservations_only=True) is None and q.peek().key == "g/2"
    # Replacing keeps the place in line and the byte count right.
    q.push(_m("g/2", MessageClass.GRID, b"longer"))
    assert q.queued_bytes(MessageClass.GRID) == len("g/2") + len("longer")


def test_bucket_refund_gives_back_at_most_its_depth():
    b = TokenBucket(1000.0, 2000.0, now=0.0)
    b.consume(1500, 0.0)
    b.refund(1000, 0.0)
    assert math.isclose(b.tokens(0.0), 1500.0)
    b.refund(5000, 0.0)
    assert b.tokens(0.0) == 2000.0  # never above the depth
    b.refund(-500, 0.0)
    assert b.tokens(0.0) == 2000.0  # a negative refund takes nothing


def test_a_frame_is_charged_its_bytes_on_the_wire_not_its_messages_alone():
    """32 messages of 200 bytes against a bucket that holds 10 of them and barely refills:
    sent in frames a quarter of their size, all of them go (without the refund, 10 would)."""
    opts = TransportOptions(budget_bps=1.0, burst_bits=16_000.0, frame_linger_s=0.05,
                            frame_max_messages=4)
    framed: list[int] = []

    def put_frame(msgs: list[QueuedMessage]) -> int:
        framed.append(len(msgs))
        return sum(m.size_bytes for m in msgs) // 4

    async def main() -> TransportStats:
        stats = TransportStats()
        seq = iter(range(1, 10_000))
        box = Outbox(opts, "gcs", RealClock(), stats, None, next_seq=lambda: next(seq),
                     put=lambda m: framed.append(1), excluded=lambda k, t: frozenset(),
                     holding=lambda: False, put_frame=put_frame)
        box.start(asyncio.get_running_loop(), RealClock().now())
        task = asyncio.create_task(box.run())
        for i in range(32):
            box.push(QueuedMessage(f"magicmap/f/master/lockdowns/r1/{i}", bytes(160),
                                   MessageClass.CONTROL), replace=False)
        done = await box.flush(20.0)
        task.cancel()
        assert done, f"only {sum(framed)} of 32 messages went"
        return stats

    stats = asyncio.run(main())
    assert sum(framed) == 32 and framed.count(4) >= 7
    # each frame gave back three quarters of what its messages were charged
    charged = 8.0 * 32 * (len("magicmap/f/master/lockdowns/r1/00") + 160 + 3)
    assert 0.5 * charged < stats.refunded_bits < 0.8 * charged
