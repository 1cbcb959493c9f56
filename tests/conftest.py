"""Shared fixtures: the backends to test on this machine."""

from __future__ import annotations

import os

import pytest
import torch

from crossdepth_ops.ops.registry import BACKENDS, backend_unavailable_reason

CPU = torch.device("cpu")


def backend_params(device: torch.device = CPU) -> list:
    """One pytest param per backend; unavailable ones are skipped with the reason."""
    params = []
    for name in BACKENDS:
        reason = backend_unavailable_reason(name, device)
        marks = [pytest.mark.skip(reason=reason)] if reason else []
        params.append(pytest.param(name, marks=marks, id=name))
    return params


@pytest.fixture(params=backend_params())
def cpu_backend(request) -> str:
    """Each backend that runs on the CPU."""
    return request.param


@pytest.fixture(scope="module")
def layout_op():
    """torch.ops.crossdepth_ops.cuda_tiled_layout, or a skip where the extension is absent."""
    lib = os.environ.get("CROSSDEPTH_OPS_CUDA_LIB")
    if lib:  # a path given must load: an error here is a failure, not a skip
        torch.ops.load_library(lib)
    else:
        from crossdepth_ops.backends import cuda  # noqa: F401  (registers the ops if built)
    op = getattr(torch.ops.crossdepth_ops, "cuda_tiled_layout", None)
    if op is None and lib:
        pytest.fail(f"CROSSDEPTH_OPS_CUDA_LIB={lib} loaded, but holds no cuda_tiled_layout")
    if op is None:
        pytest.skip("the C++/CUDA extension is not built (or CROSSDEPTH_OPS_CUDA_LIB not set)")
    return op
