"""ppobr's benchmark suite (``python -m benchmarks ...``)."""
