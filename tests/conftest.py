"""Shared fixtures: the dataset folder, a quiet wgpu environment, and the GPU context."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_xdg = Path(tempfile.gettempdir()) / "magicmap-xdg"
_xdg.mkdir(mode=0o700, exist_ok=True)
os.environ.setdefault("XDG_RUNTIME_DIR", str(_xdg))

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def datasets_dir() -> Path:
    """``../shared/datasets`` beside the checkout, or ``$MAGICMAP_DATASETS``."""
    env = os.environ.get("MAGICMAP_DATASETS")
    return Path(env) if env else (PROJECT_ROOT.parent / "shared" / "datasets")


@pytest.fixture(scope="session")
def datasets() -> Path:
    d = datasets_dir()
    if not d.is_dir():
        pytest.skip(f"shared datasets not found at {d} (set MAGICMAP_DATASETS)")
    return d


@pytest.fixture(scope="session")
def gpu():
    """The process GPU context (lavapipe on CI); skips when no adapter exists."""
    from agent.gpu import get_context

    ctx = get_context()
    if ctx is None:
        pytest.skip("no wgpu adapter (install mesa-vulkan-drivers)")
    return ctx
