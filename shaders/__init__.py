"""WGSL compute shaders, shipped as package data and loaded with importlib.resources."""

from importlib import resources


def load(name: str) -> str:
    """Return the WGSL source of ``name`` (for example ``"smoke.wgsl"``)."""
    return resources.files(__name__).joinpath(name).read_text(encoding="utf-8")
