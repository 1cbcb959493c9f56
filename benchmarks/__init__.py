"""Benchmarks of crossdepth_ops against the attention a user would pick instead.

``python -m benchmarks.report`` runs the comparison report (see docs/benchmarks.md);
``pytest benchmarks/`` runs the per-op pytest-benchmark suites. Neither runs in ``pytest tests/``.
"""
