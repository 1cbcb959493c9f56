"""pytest-benchmark: cdo.window_neighbors (explicit CSR lists) per backend x config."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

import crossdepth_ops as cdo
from benchmarks.inputs import BenchInputs
from benchmarks.measure import available_memory, fmt_bytes
from crossdepth_ops.ops import registry


@pytest.mark.parametrize("backend", list(registry.BACKENDS))
def test_window_neighbors(
    bench_run: Callable[..., None],
    bench_inputs: Callable[[str, torch.dtype], BenchInputs],
    require_backend: Callable[[str], None],
    bench_device: torch.device,
    backend: str,
    config_name: str,
) -> None:
    require_backend(backend)
    inp = bench_inputs(config_name, torch.float32)
    # nbr_index (pairs,) int64 plus the backend's temporaries: about three times that
    need, free = 24 * inp.stats.pairs, available_memory(bench_device)
    if need > free:
        pytest.skip(f"needs ~{fmt_bytes(need)}, {fmt_bytes(free)} available")
    bench_run(lambda: cdo.window_neighbors(inp.grid, backend=backend), **inp.stats.as_dict())
