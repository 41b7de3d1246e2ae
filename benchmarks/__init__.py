"""Speed benchmarks, run on demand from the repository (``python -m benchmarks.NAME``); not installed."""
