"""cookstate benchmark suite (see benchmarks/README.md): python -m benchmarks.run [--ci]."""
