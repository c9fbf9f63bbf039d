"""Benchmarks: each prints one JSON line (medians of repeated runs, peers in the same run)."""
