"""Benchmarks that print the project's speed figures (never timed tests)."""
