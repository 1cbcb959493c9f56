"""Backend selection: auto by device, dtype and head dim, the environment override, errors
(docs/spec.md section 6)."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.ops import registry

from .helpers import random_rig_grid

CPU = torch.device("cpu")


@pytest.fixture
def fresh_registry(monkeypatch):
    """The registry with its caches emptied before and after the test (for patched
    backends)."""
    caches = (registry._import, registry._device_reason, registry._auto)

    def clear() -> None:
        for cache in caches:
            cache.cache_clear()

    clear()
    yield monkeypatch
    monkeypatch.undo()
    clear()


def test_auto_takes_the_first_backend_of_the_order_that_runs():
    expected = next(n for n in registry.AUTO_ORDER["cpu"]
                    if cdo.backend_unavailable_reason(n, CPU) is None)
    assert registry.resolve_backend("auto", CPU) == expected


def test_torch_is_always_available():
    assert "torch" in cdo.available_backends(CPU)
    assert cdo.backend_unavailable_reason("torch", CPU) is None


def test_auto_falls_through_on_an_unsupported_dtype():
    """bfloat16 on the CPU: Warp (float32/float64 only) is passed over for torch, and the
    reason says so."""
    assert registry.resolve_backend("auto", CPU, dtype=torch.bfloat16, head_dim=8) == "torch"
    reason = cdo.backend_unavailable_reason("warp", CPU, dtype=torch.bfloat16)
    assert reason is not None and "dtypes" in reason
    auto = cdo.backend_unavailable_reason("auto", CPU, dtype=torch.bfloat16)
    assert auto is not None and "auto picks 'torch'" in auto and "warp:" in auto


def test_auto_falls_through_on_a_head_dim_limit(fresh_registry):
    limited = registry.AttentionSupport(registry.FLOAT_DTYPES, 4)
    fresh_registry.setitem(registry.ATTENTION_SUPPORT, "warp", limited)
    fresh_registry.setitem(registry.BACKENDS, "warp", "crossdepth_ops.backends.torch_ref")
    assert registry.resolve_backend("auto", CPU, dtype=torch.float32, head_dim=4) == "warp"
    assert registry.resolve_backend("auto", CPU, dtype=torch.float32, head_dim=5) == "torch"
    reason = cdo.backend_unavailable_reason("warp", CPU, head_dim=5)
    assert reason is not None and "C <= 4" in reason


def test_public_attention_with_bf16_on_cpu_works_with_auto():
    grid = random_rig_grid(60, 3, 0)
    q = torch.randn(60, 2, 4, dtype=torch.bfloat16)
    out = cdo.windowed_attention(q, q, q, grid)
    assert out.dtype == torch.bfloat16
    ref = cdo.windowed_attention(q, q, q, grid, backend="torch")
    assert torch.equal(out, ref)


def test_an_absent_backend_module_is_unavailable_with_the_import_error(fresh_registry):
    fresh_registry.setitem(registry.BACKENDS, "triton", "crossdepth_ops.backends.no_such")
    reason = cdo.backend_unavailable_reason("triton", CPU)
    assert reason is not None and "cannot be imported" in reason and "no_such" in reason
    assert "triton" not in cdo.available_backends(CPU)
    with pytest.raises(RuntimeError, match="backend 'triton' is not available"):
        registry.resolve_backend("triton", CPU)


def test_environment_replaces_auto(monkeypatch):
    monkeypatch.setenv(registry.ENV_VAR, "torch")
    assert registry.resolve_backend("auto", CPU) == "torch"
    monkeypatch.setenv(registry.ENV_VAR, "cuda")
    with pytest.raises(RuntimeError, match="backend 'cuda' is not available"):
        registry.resolve_backend("auto", CPU)
    with pytest.raises(RuntimeError, match="backend 'cuda' is not available"):
        registry.resolve_backend("auto", CPU, dtype=torch.float32, head_dim=4)
    monkeypatch.setenv(registry.ENV_VAR, "nope")
    with pytest.raises(ValueError, match="CROSSDEPTH_OPS_BACKEND: expected one of"):
        registry.resolve_backend("auto", CPU)


def test_explicit_backend_wins_over_environment(monkeypatch):
    monkeypatch.setenv(registry.ENV_VAR, "cuda")
    assert registry.resolve_backend("torch", CPU) == "torch"


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend: expected one of"):
        cdo.backend_unavailable_reason("opencl", CPU)
    with pytest.raises(ValueError, match="backend: expected one of"):
        registry.resolve_backend("opencl", CPU)
