"""A ROS 2 node as rmw_zenoh makes one, on a Zenoh session: its liveliness token, and
publishers and subscriptions that key, attach and announce their samples as rmw_zenoh does.

``RosNode(session, domain, namespace, name, mapping)``: ``publisher(topic, msgtype, latched)``
declares a Zenoh publisher on the topic's key (an advanced publisher with a one-sample cache
when ``latched``: rmw_zenoh's transient-local durability, so a subscriber that joins late gets
the latest sample) and its ``MP`` token; ``put(msg)`` serialises the message to CDR with rosbags
and sends it with rmw_zenoh's attachment. ``subscribe(topic, msgtype, callback)`` declares the
subscriber and its ``MS`` token; the callback gets the raw CDR bytes and the attachment (None
when the sample has none, as from zenoh-bridge-ros2dds).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext

from agent.ros2 import liveliness as lv
from agent.ros2.attachment import Attachment
from agent.ros2.keys import Mapping, full_topic, topic_key
from agent.ros2.types import typestore

CDR = "application/cdr"
MAX_SAMPLE_BYTES = 16 * 1024 * 1024
"""Largest sample a subscription takes (a scan or an odometry message is kilobytes); larger
ones are counted in ``oversize`` and dropped before decoding."""


class RosPublisher:
    def __init__(self, node: RosNode, topic: str, msgtype: str, latched: bool) -> None:
        self.topic, self.msgtype = topic, msgtype
        self.key = topic_key(node.mapping, node.info.domain, topic, msgtype)
        eid = node.next_id()
        qos = lv.QOS_LATCHED if latched else lv.QOS_DEFAULT
        self.token_key = node.info.endpoint(eid, lv.PUBLISHER, topic, msgtype, qos)
        self.gid = lv.gid(self.token_key)
        s = node.session
        if latched:
            self._pub = zenoh.ext.declare_advanced_publisher(
                s, self.key, encoding=CDR, cache=zenoh.ext.CacheConfig(max_samples=1),
                publisher_detection=True)
        else:
            self._pub = s.declare_publisher(self.key, encoding=CDR)
        self._token = s.liveliness().declare_token(self.token_key)
        self._seq = itertools.count(1)
        self.sent = 0
        self.bytes = 0

    def put_cdr(self, data: bytes | memoryview) -> None:
        att = Attachment(next(self._seq), time.time_ns(), self.gid).encode()
        self._pub.put(bytes(data), attachment=att)
        self.sent += 1
        self.bytes += len(data)

    def put(self, msg: Any) -> int:
        """Serialise and send ``msg``; returns the CDR size in bytes."""
        data = typestore().serialize_cdr(msg, self.msgtype)
        self.put_cdr(data)
        return len(data)

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class RosSubscription:
    def __init__(self, node: RosNode, topic: str, msgtype: str,
                 callback: Callable[[bytes, Attachment | None, str], None],
                 latched: bool = False, any_hash: bool = False,
                 max_bytes: int = MAX_SAMPLE_BYTES) -> None:
        self.topic, self.msgtype = topic, msgtype
        self.key = topic_key(node.mapping, node.info.domain, topic, msgtype, any_hash=any_hash)
        qos = lv.QOS_LATCHED if latched else lv.QOS_DEFAULT
        self.token_key = node.info.endpoint(node.next_id(), lv.SUBSCRIPTION, topic, msgtype, qos)
        self.bad_attachments = 0
        self.oversize = 0

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
            if len(sample.payload) > max_bytes:
                self.oversize += 1
                return
            att = None
            if sample.attachment is not None:
                try:
                    att = Attachment.decode(sample.attachment.to_bytes())
                except ValueError:
                    self.bad_attachments += 1
            callback(sample.payload.to_bytes(), att, str(sample.key_expr))

        s = node.session
        if latched:
            self._sub = zenoh.ext.declare_advanced_subscriber(
                s, self.key, on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1))
        else:
            self._sub = s.declare_subscriber(self.key, on_sample)
        self._token = s.liveliness().declare_token(self.token_key)

    def close(self) -> None:
        self._token.undeclare()
        self._sub.undeclare()


class RosNode:
    """One ROS 2 node on ``session`` (a session of its own: the ROS side's, not the fleet's)."""

    def __init__(self, session: zenoh.Session, domain: int, namespace: str, name: str,
                 mapping: Mapping = "rmw_zenoh") -> None:
        self.session = session
        self.mapping = mapping
        self.namespace = "/" + namespace.strip("/")
        self._ids = itertools.count(1)
        zid = str(session.info.zid())
        self.info = lv.Node(domain, zid, 0, self.namespace, name)
        self._token = session.liveliness().declare_token(self.info.token())
        self.endpoints: list[RosPublisher | RosSubscription] = []

    def next_id(self) -> int:
        return next(self._ids)

    def resolve(self, topic: str) -> str:
        return full_topic(self.namespace, topic)

    def publisher(self, topic: str, msgtype: str, latched: bool = False) -> RosPublisher:
        pub = RosPublisher(self, self.resolve(topic), msgtype, latched)
        self.endpoints.append(pub)
        return pub

    def subscribe(self, topic: str, msgtype: str,
                  callback: Callable[[bytes, Attachment | None, str], None],
                  latched: bool = False, any_hash: bool = False) -> RosSubscription:
        sub = RosSubscription(self, self.resolve(topic), msgtype, callback, latched, any_hash)
        self.endpoints.append(sub)
        return sub

    def close(self) -> None:
        if self._token is None:
            return
        for e in self.endpoints:
            e.close()
        self.endpoints.clear()
        self._token.undeclare()
        self._token = None


def open_session(connect: list[str], listen: list[str] | None = None, mode: str = "peer",
                 multicast: bool = False) -> zenoh.Session:
    """The ROS side's Zenoh session, configured as rmw_zenoh's default: a peer that connects
    to the ROS router (``tcp/localhost:7447``), without multicast scouting, with timestamps
    (the advanced publisher of transient-local topics orders its cache by them)."""
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or ["tcp/127.0.0.1:0"])))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    conf.insert_json5("timestamping/enabled", "true")
    return zenoh.open(conf)
