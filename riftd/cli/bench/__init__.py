"""``riftd bench ...``: benchmarks that print their figures and write reports (docs/performance.md)."""
