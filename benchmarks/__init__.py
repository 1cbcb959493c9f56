"""Benchmarks of crossdepth_ops against the attention a user would pick instead.

``python -m benchmarks.report`` runs the comparison report (see docs/benchmarks.md) into the
ignored benchmarks/out/, ``--save`` also into benchmarks/results/<card>/;
``python -m benchmarks.readme_table --write`` fills the README's performance table from those
results; ``pytest benchmarks/`` runs the per-op pytest-benchmark suites. None of them runs in
``pytest tests/``.
"""
