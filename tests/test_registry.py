"""Backend selection: auto, the environment override, errors (SPEC.md section 6)."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.ops import registry

CPU = torch.device("cpu")


def test_auto_picks_an_available_backend():
    name = registry.resolve_backend("auto", CPU)
    assert name in cdo.available_backends(CPU)
    assert name == registry.AUTO_ORDER["cpu"][0] or name == "torch"


def test_torch_is_always_available():
    assert "torch" in cdo.available_backends(CPU)
    assert cdo.backend_unavailable_reason("torch", CPU) is None


def test_environment_overrides_auto(monkeypatch):
    monkeypatch.setenv(registry.ENV_VAR, "torch")
    assert registry.resolve_backend("auto", CPU) == "torch"
    monkeypatch.setenv(registry.ENV_VAR, "cuda")
    with pytest.raises(RuntimeError, match="backend 'cuda' is not available"):
        registry.resolve_backend("auto", CPU)
    monkeypatch.setenv(registry.ENV_VAR, "nope")
    with pytest.raises(ValueError, match="CROSSDEPTH_OPS_BACKEND: expected one of"):
        registry.resolve_backend("auto", CPU)


def test_explicit_backend_wins_over_environment(monkeypatch):
    monkeypatch.setenv(registry.ENV_VAR, "cuda")
    assert registry.resolve_backend("torch", CPU) == "torch"


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend: expected one of"):
        cdo.backend_unavailable_reason("opencl", CPU)
