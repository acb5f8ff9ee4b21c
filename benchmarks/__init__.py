"""Benchmarks: each ``bench_<name>.py`` has ``run(argv) -> dict`` and ``markdown(result) -> str``.

Every figure is printed beside a baseline measured in the same run (the paper's figure, gtsam,
a NumPy reference, brute force). None of this runs in the test suite.
"""
