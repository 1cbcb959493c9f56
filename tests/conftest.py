"""Shared fixtures: the backends to test on this machine."""

from __future__ import annotations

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
