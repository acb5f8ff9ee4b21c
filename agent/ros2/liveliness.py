"""rmw_zenoh's graph: the liveliness tokens by which ROS 2 tools see nodes and topics.

A token's key (``liveliness_utils.cpp``, Jazzy and later) is::

    @ros2_lv/<domain>/<zid>/<nid>/<eid>/<NN|MP|MS>/<enclave>/<namespace>/<node>
        [/<topic>/<type>/<type hash>/<qos>]

with ``/`` inside a name replaced by ``%`` (so the root namespace ``/`` is ``%``), ``type`` the
DDS name (``nav_msgs::msg::dds_::OccupancyGrid_``), and ``qos`` rmw_zenoh's compact form in which
a field equal to its default is left empty: ``::,10:,:,:,,`` is reliable, volatile, keep last 10
(the default of ``rclcpp``); ``:1:,1:,:,:,,`` is transient local with depth 1 (a latched topic
such as ``/map`` or ``/tf_static``). An entity's GID is a hash of its token's key.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from agent.ros2.types import dds_name, type_hash

ADMIN = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"

QOS_DEFAULT = "::,10:,:,:,,"
"""Reliable, volatile, keep last 10 (``rclcpp::QoS(10)``)."""
QOS_LATCHED = ":1:,1:,:,:,,"
"""Transient local, keep last 1 (``/map``, ``/tf_static``)."""


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


@dataclass(frozen=True)
class Node:
    domain: int
    zid: str
    nid: int
    namespace: str
    name: str
    enclave: str = "/"

    def _head(self, eid: int, kind: str) -> str:
        ns = self.namespace if self.namespace.startswith("/") else "/" + self.namespace
        return (f"{ADMIN}/{self.domain}/{self.zid}/{self.nid}/{eid}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(ns)}/{mangle(self.name)}")

    def token(self) -> str:
        """The node's own token (its entity id is its node id, as rmw_zenoh's)."""
        return self._head(self.nid, NODE)

    def endpoint(self, eid: int, kind: str, topic: str, msgtype: str,
                 qos: str = QOS_DEFAULT) -> str:
        """A publisher's (``MP``) or subscription's (``MS``) token for ``topic`` (absolute)."""
        return (f"{self._head(eid, kind)}/{mangle(topic)}/{dds_name(msgtype)}/"
                f"{type_hash(msgtype)}/{qos}")


def gid(token: str) -> bytes:
    """A 16-byte GID for an entity, derived from its token's key (rmw_zenoh uses XXH3-128 of
    the same key; any stable 16 bytes identify the entity to a subscriber)."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


@dataclass(frozen=True)
class Token:
    """A parsed token (what ``ros2 topic list`` reads from the graph)."""

    domain: int
    zid: str
    kind: str
    namespace: str
    node: str
    topic: str | None = None
    msgtype: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse(key: str) -> Token:
    """Parse a token key; raises ValueError when it is not one."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN or parts[5] not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"not an rmw_zenoh liveliness token: {key!r}")
    tok = Token(int(parts[1]), parts[2], parts[5], demangle(parts[7]), demangle(parts[8]))
    if parts[5] == NODE:
        return tok
    if len(parts) < 13:
        raise ValueError(f"endpoint token without topic, type, hash and QoS: {key!r}")
    pkg_type = parts[10]
    return Token(tok.domain, tok.zid, tok.kind, tok.namespace, tok.node, demangle(parts[9]),
                 _ros_type(pkg_type), parts[11], parts[12])


def _ros_type(dds: str) -> str:
    """``nav_msgs::msg::dds_::OccupancyGrid_`` -> ``nav_msgs/msg/OccupancyGrid``."""
    bits = dds.split("::")
    if len(bits) == 4 and bits[2] == "dds_" and bits[3].endswith("_"):
        return f"{bits[0]}/{bits[1]}/{bits[3][:-1]}"
    return dds.replace("::", "/")
