"""The map builder: the pose-graph optimiser, the submap matcher and the global-map builder.

Each part is pure computation on arrays (no Zenoh, no asyncio) so the agent runtime, the
command-line tools and the benchmarks drive the same code.
"""
