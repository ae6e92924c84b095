"""Benchmarks that print numbers (latency, accuracy, node)."""
