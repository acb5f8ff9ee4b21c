"""The magicmap agent: the one process every robot and the GCS run."""

__version__ = "0.1.0"
