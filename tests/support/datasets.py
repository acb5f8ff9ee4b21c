"""Paths into ../shared/datasets/ that tests share; a missing file fails, never skips."""

from __future__ import annotations

from pathlib import Path

import pytest


def corrected_path(datasets: Path, name: str) -> Path:
    """The corrected keyframe log of environment ``name`` (``carmen_corrected/``)."""
    path = datasets / "carmen_corrected" / f"{name}-corrected.log.gz"
    if not path.exists():
        pytest.fail(f"{path} missing: the corrected logs come with ../shared/datasets/")
    return path
