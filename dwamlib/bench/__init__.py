"""Benchmarks that print measured numbers: ``python -m dwamlib bench NAME``."""
