"""Shared fixtures: the dataset folder, a quiet wgpu environment, and the GPU context.

Under ``CI`` (any non-empty value) a skipped test is an error: what a test needs is an install
step (``make test`` / the ``test`` extras), never a reason to skip (docs/DESIGN.md, Tests).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_xdg = Path(tempfile.gettempdir()) / "magicmap-xdg"
_xdg.mkdir(mode=0o700, exist_ok=True)
os.environ.setdefault("XDG_RUNTIME_DIR", str(_xdg))

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _fail_skip(report) -> None:
    """Turn a skip report into a failure that names the skip's reason."""
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    report.outcome = "failed"
    report.longrepr = f"skipped under CI (a skip is a failure in CI): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if _in_ci() and report.skipped and not hasattr(report, "wasxfail"):
        _fail_skip(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if _in_ci() and report.skipped:
        _fail_skip(report)


def datasets_dir() -> Path:
    """``../shared/datasets`` beside the checkout, or ``$MAGICMAP_DATASETS``."""
    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else (PROJECT_ROOT.parent / "shared" / "datasets")


@pytest.fixture(scope="session")
def datasets() -> Path:
    """The development datasets; a test that needs them fails (never skips) without them."""
    d = datasets_dir()
    if not d.is_dir():
        pytest.fail(f"shared datasets not found at {d}: check out ../shared beside the "
                    "repository or set MAGICMAP_DATASETS", pytrace=False)
    return d


@pytest.fixture(scope="session")
def gpu():
    """The process GPU context (lavapipe on CI); fails when no adapter exists."""
    from agent.gpu import get_context

    ctx = get_context()
    if ctx is None:
        pytest.fail("no wgpu adapter: run `make vulkan` (installs Mesa's lavapipe)",
                    pytrace=False)
    return ctx
