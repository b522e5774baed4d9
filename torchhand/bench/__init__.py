"""Benchmarks: timing helpers and the benchmark suites behind ``torchhand bench``."""
