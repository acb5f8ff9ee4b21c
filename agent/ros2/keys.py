"""The Zenoh key of a ROS 2 topic, under either mapping a robot may use.

- ``rmw_zenoh`` (ROS 2's Zenoh middleware):
  ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/RIHS01_<hash>``, the topic without its leading
  and trailing ``/``.
- ``bridge`` (zenoh-bridge-ros2dds, for DDS robots): the topic name alone, ``scan`` or
  ``robot1/scan`` (the bridge's default, no namespace or domain in the key).

A subscriber of the rmw_zenoh mapping may also match any type hash (``*``), for robots of a
distribution whose hash differs (Humble's rmw_zenoh keys carry ``TypeHashNotSupported``).
"""

from __future__ import annotations

import re
from typing import Literal

from agent.ros2.types import dds_name, type_hash

Mapping = Literal["rmw_zenoh", "bridge"]
MAPPINGS = ("rmw_zenoh", "bridge")

_TOPIC = re.compile(r"^/?[A-Za-z_~][A-Za-z0-9_/~{}]*$")


def full_topic(namespace: str, topic: str) -> str:
    """``/ns/topic`` for a relative topic, ``topic`` itself when absolute (ROS's rule)."""
    if not _TOPIC.match(topic) or "//" in topic:
        raise ValueError(f"bad ROS topic name {topic!r}")
    if topic.startswith("/"):
        return topic
    ns = namespace.strip("/")
    return f"/{ns}/{topic}" if ns else f"/{topic}"


def topic_key(mapping: Mapping, domain: int, topic: str, msgtype: str,
              any_hash: bool = False) -> str:
    """The key a ROS topic's samples travel on (``topic`` absolute, ``/scan``)."""
    name = topic.strip("/")
    if mapping == "bridge":
        return name
    if mapping != "rmw_zenoh":
        raise ValueError(f"key mapping must be one of {MAPPINGS}, got {mapping!r}")
    if not 0 <= domain <= 232:
        raise ValueError(f"ROS domain {domain} is outside 0..232")
    return f"{domain}/{name}/{dds_name(msgtype)}/{'*' if any_hash else type_hash(msgtype)}"
