"""Benchmarks: measured speed of each part beside its limit or baseline (formation-bench)."""
