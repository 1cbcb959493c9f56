"""pytest-benchmark: cdo.cylinder_bin per backend x config x points dtype."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

import crossdepth_ops as cdo
from benchmarks.inputs import BenchInputs, parse_dtype
from crossdepth_ops.ops import registry


@pytest.mark.parametrize("dtype", ["fp32", "fp64"])
@pytest.mark.parametrize("backend", list(registry.BACKENDS))
def test_cylinder_bin(
    bench_run: Callable[..., None],
    bench_inputs: Callable[[str, torch.dtype], BenchInputs],
    require_backend: Callable[[str], None],
    backend: str,
    config_name: str,
    dtype: str,
) -> None:
    require_backend(backend)
    inp = bench_inputs(config_name, torch.float32)
    points = inp.points.to(parse_dtype(dtype))
    bench_run(
        lambda: cdo.cylinder_bin(points, frame_id=inp.frame_id, n_frames=inp.n_frames,
                                 backend=backend),
        **inp.stats.as_dict(),
    )
