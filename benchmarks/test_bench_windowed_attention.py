"""pytest-benchmark: cdo.windowed_attention per backend x config x dtype x pass (fwd, fwd+bwd)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

from benchmarks.inputs import BenchInputs, parse_dtype
from benchmarks.measure import available_memory, fmt_bytes
from benchmarks.methods import Ours, run_pass
from crossdepth_ops.ops import registry


@pytest.mark.parametrize("pass_", ["fwd", "fwd+bwd"])
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("backend", list(registry.BACKENDS))
def test_windowed_attention(
    bench_run: Callable[..., None],
    bench_inputs: Callable[[str, torch.dtype], BenchInputs],
    require_backend: Callable[[str], None],
    bench_device: torch.device,
    backend: str,
    config_name: str,
    dtype: str,
    pass_: str,
) -> None:
    require_backend(backend)
    method = Ours(backend)
    reason = method.unavailable_reason(bench_device, parse_dtype(dtype))
    if reason is not None:
        pytest.skip(reason)
    inp = bench_inputs(config_name, parse_dtype(dtype))
    need, free = method.estimate_bytes(inp, pass_), available_memory(bench_device)
    if need > free:
        pytest.skip(f"needs ~{fmt_bytes(need)}, {fmt_bytes(free)} available")
    bench_run(run_pass(method, inp, pass_), pass_=pass_, **inp.stats.as_dict())
