"""Autocast and double backward through the public attention (docs/spec.md sections 4, 6)."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.nn import CrossImageAttention

from .helpers import random_rig_grid

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _rig_inputs(device: str, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, F, Hp, Wp) features and (B, N, Hp, Wp, 3) points of two small frames."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 3, 16, 4, 6, generator=g)
    points = torch.randn(2, 3, 4, 6, 3, generator=g) * 4
    return x.to(device), points.to(device)


def _train_step_under_autocast(backend: str, device: str, dtype: torch.dtype):
    torch.manual_seed(0)
    module = CrossImageAttention(16, num_heads=2, n_theta=24, n_h=6, backend=backend).to(device)
    x, points = _rig_inputs(device)
    x.requires_grad_(True)
    with torch.autocast(device, dtype=dtype):
        out = module(x, points=points)
        loss = out.float().square().mean()
    loss.backward()
    return out, x.grad, module.qkv.weight.grad


@pytest.mark.parametrize("backend", ["auto", "torch", "warp"])
def test_cross_image_attention_trains_under_cpu_autocast_bf16(backend):
    reason = cdo.backend_unavailable_reason(backend, torch.device("cpu"))
    if reason is not None:
        pytest.skip(reason)
    out, x_grad, w_grad = _train_step_under_autocast(backend, "cpu", torch.bfloat16)
    assert out.dtype == torch.bfloat16  # the output projection runs in bf16 under autocast
    assert x_grad.dtype == torch.float32 and w_grad.dtype == torch.float32
    assert torch.isfinite(x_grad).all() and torch.isfinite(w_grad).all()
    # The gradients agree with float32 training to bf16 accuracy.
    _, x_ref, w_ref = _train_step_float32(backend, "cpu")
    for got, ref in ((x_grad, x_ref), (w_grad, w_ref)):
        assert (got - ref).norm() <= 5e-2 * ref.norm()


def _train_step_float32(backend: str, device: str):
    torch.manual_seed(0)
    module = CrossImageAttention(16, num_heads=2, n_theta=24, n_h=6, backend=backend).to(device)
    x, points = _rig_inputs(device)
    x.requires_grad_(True)
    out = module(x, points=points)
    out.float().square().mean().backward()
    return out, x.grad, module.qkv.weight.grad


@CUDA
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("backend", ["auto", "cuda", "triton", "warp", "torch"])
def test_cross_image_attention_trains_under_cuda_autocast(backend, dtype):
    reason = cdo.backend_unavailable_reason(backend, torch.device("cuda"))
    if reason is not None:
        pytest.skip(reason)
    out, x_grad, w_grad = _train_step_under_autocast(backend, "cuda", dtype)
    assert out.dtype == dtype
    assert torch.isfinite(x_grad).all() and torch.isfinite(w_grad).all()
    _, x_ref, w_ref = _train_step_float32(backend, "cuda")
    for got, ref in ((x_grad, x_ref), (w_grad, w_ref)):
        assert (got - ref).norm() <= 5e-2 * ref.norm()


def test_attention_runs_in_the_autocast_dtype_where_the_backend_supports_it(cpu_backend):
    """bf16 autocast on the CPU: q, k, v (float32) are cast to bf16 for a backend that takes
    bf16, else to float32; the result equals the explicit cast's, bit for bit."""
    grid = random_rig_grid(90, 3, 1, backend=cpu_backend)
    q, k, v = (torch.randn(90, 2, 8) for _ in range(3))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
    supported = cdo.backend_unavailable_reason(
        cpu_backend, torch.device("cpu"), dtype=torch.bfloat16) is None
    expected_dtype = torch.bfloat16 if supported else torch.float32
    assert out.dtype == expected_dtype
    ref = cdo.windowed_attention(*(t.to(expected_dtype) for t in (q, k, v)), grid,
                                 backend=cpu_backend)
    assert torch.equal(out, ref)


def test_auto_under_autocast_picks_a_backend_for_the_autocast_dtype():
    grid = random_rig_grid(90, 3, 2)
    q = torch.randn(90, 2, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cdo.windowed_attention(q, q, q, grid)
    assert out.dtype == torch.bfloat16
    assert torch.equal(out, cdo.windowed_attention(*(q.bfloat16(),) * 3, grid, backend="torch"))


def test_float64_is_left_alone_by_autocast():
    grid = random_rig_grid(60, 3, 3)
    q = torch.randn(60, 2, 4, dtype=torch.float64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cdo.windowed_attention(q, q, q, grid, backend="torch")
    assert out.dtype == torch.float64
    assert torch.equal(out, cdo.windowed_attention(q, q, q, grid, backend="torch"))


def test_double_backward_raises_a_clear_error(cpu_backend):
    grid = random_rig_grid(80, 3, 4, backend=cpu_backend)
    q, k, v = (torch.randn(80, 2, 4, dtype=torch.float64, requires_grad=True) for _ in range(3))
    out = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
    grads = torch.autograd.grad(out.square().sum(), (q, k, v), create_graph=True)
    assert all(g.requires_grad for g in grads)
    with pytest.raises(RuntimeError, match="double backward is not supported"):
        torch.autograd.grad(grads[0].sum() + q.sum(), q)


def test_first_order_gradients_with_create_graph_are_the_plain_ones(cpu_backend):
    grid = random_rig_grid(80, 3, 5, backend=cpu_backend)
    q, k, v = (torch.randn(80, 2, 4, dtype=torch.float64, requires_grad=True) for _ in range(3))
    loss = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).square().sum()
    with_graph = torch.autograd.grad(loss, (q, k, v), create_graph=True, retain_graph=True)
    plain = torch.autograd.grad(loss, (q, k, v))
    for a, b in zip(with_graph, plain, strict=True):
        assert torch.equal(a.detach(), b)
