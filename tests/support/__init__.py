"""Test fixtures shared by the tests, the benchmarks and the source-tree tools (``deploy/``):
synthetic worlds, scans and submaps. Not part of the installed package."""
