"""Shared by the netns/hostile/auth/load tests: import the lab, skip cleanly without root.

The lab lives in ``deploy/netns`` (a source-tree tool, not part of the installed package), so the
repository root is put on ``sys.path`` here.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from deploy.netns import NetnsLab, available  # noqa: E402


def require_netns() -> None:
    """Skip (with the reason) unless this process can create network namespaces."""
    ok, why = available()
    if not ok:
        pytest.skip(f"netns lab unavailable: {why}")


__all__ = ["NetnsLab", "ROOT", "require_netns"]
