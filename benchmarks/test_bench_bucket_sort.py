"""pytest-benchmark: cdo.bucket_sort per backend x config (cells are int64: no dtype axis)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

import crossdepth_ops as cdo
from benchmarks.inputs import BenchInputs
from crossdepth_ops.ops import registry


@pytest.mark.parametrize("backend", list(registry.BACKENDS))
def test_bucket_sort(
    bench_run: Callable[..., None],
    bench_inputs: Callable[[str, torch.dtype], BenchInputs],
    require_backend: Callable[[str], None],
    backend: str,
    config_name: str,
) -> None:
    require_backend(backend)
    inp = bench_inputs(config_name, torch.float32)
    grid = inp.grid
    bench_run(lambda: cdo.bucket_sort(grid.cell, grid.n_cells, backend=backend),
              **inp.stats.as_dict())
