"""Multi-host test harness: network namespaces joined by a bridge, rate caps, dropouts.

See :mod:`deploy.netns.lab` and ``docs/operations.md``. ``python -m deploy.netns cleanup``
removes the namespaces of labs whose process died.
"""

from deploy.netns.lab import (
    DEFAULT_SUBNET,
    NAME_ROOT,
    Host,
    NetnsError,
    NetnsLab,
    available,
    cleanup_leftovers,
    list_namespaces,
)

__all__ = ["DEFAULT_SUBNET", "NAME_ROOT", "Host", "NetnsError", "NetnsLab", "available",
           "cleanup_leftovers", "list_namespaces"]
