"""Shared by the netns/hostile/auth/load tests: import the lab; fail with the reason without it.

The lab lives in ``deploy/netns`` (a source-tree tool, not part of the installed package), so the
repository root is put on ``sys.path`` here.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from deploy.netns import NetnsLab, available  # noqa: E402


def require_netns() -> None:
    """Fail (with the reason) unless this process can create network namespaces: the netns
    tests need root and iproute2, which ``make test`` installs (``deploy/ensure_iproute2.sh``)."""
    ok, why = available()
    if not ok:
        pytest.fail(f"netns lab unavailable: {why} (run the tests as root after "
                    "`make test`'s install steps)", pytrace=False)


__all__ = ["NetnsLab", "ROOT", "require_netns"]
