"""Benchmarks run on demand: the paper's evaluation and speed measurements."""
