"""Benchmarks run as ``lowfc bench NAME``: each prints a table and can write JSON."""
