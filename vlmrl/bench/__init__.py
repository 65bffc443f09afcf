"""Throughput benchmarks; each prints one JSON object (`vlmrl bench <name> --json`)."""
