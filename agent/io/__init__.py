"""Readers and writers for files from outside the agent (pose-graph benchmarks, logs)."""
