"""Throughput benchmarks, run from a checkout (not installed with pcx): `python -m benchmarks.<name>` from the
repository root, e.g. `python -m benchmarks.env_throughput`. Results go to benchmarks/results/."""
