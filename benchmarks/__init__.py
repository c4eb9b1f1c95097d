"""Benchmarks: each ``bench_*.py`` module measures a real code path against its baseline in the same run."""
