"""Throughput and latency benchmarks (run with `lbdsil bench ...`, never timed in tests)."""
