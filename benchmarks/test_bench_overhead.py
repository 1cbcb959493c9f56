"""pytest-benchmark: host time of a public call, the eager overhead around the kernels.

    pytest benchmarks/test_bench_overhead.py --benchmark-only

``stubbed`` cases run the public functions on tiny CPU tensors with every kernel replaced by
a stub that returns precomputed outputs, and with the CPU-only value checks off (they never
run on CUDA tensors): what is left is what every call pays on the host before any kernel
(argument checks, backend resolution, the operator dispatch, the autograd.Function), on any
machine. ``cuda`` cases time the same calls with the real CUDA kernels on tiny inputs,
without synchronising: the host time of the call including its kernel launches.
The goal on a GPU host is <= 10 us per attention call (docs/kernels.md, open performance gaps).
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops import checks
from crossdepth_ops.ops import custom_ops

T, HEADS, DIM = 64, 2, 8
GRID = {"n_theta": 24, "n_h": 6, "window": 5}
ROUNDS, ITERATIONS = 20, 200


class _StubKernels:
    """A backend module whose kernels return precomputed outputs."""

    def __init__(self, grid: cdo.CylinderGrid, q: torch.Tensor) -> None:
        self.grid = grid
        self.out = torch.zeros_like(q)
        self.lse = torch.zeros(q.shape[:2])
        self.grads = (torch.zeros_like(q),) * 3

    def cylinder_bin(self, *args: object) -> tuple[torch.Tensor, torch.Tensor]:
        return self.grid.cell, self.grid.h_range

    def bucket_sort(self, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.grid.order, self.grid.offsets, self.grid.max_occupancy

    def windowed_attention_fwd(self, *args: object) -> tuple[torch.Tensor, torch.Tensor]:
        return self.out, self.lse

    def windowed_attention_bwd(self, *args: object) -> tuple[torch.Tensor, ...]:
        return self.grads


def _inputs(device: torch.device) -> dict:
    g = torch.Generator().manual_seed(0)
    points = (torch.randn(T, 3, generator=g) * 4).to(device)
    image_id = torch.randint(0, 3, (T,), generator=g).to(device)
    qkv = [torch.randn(T, HEADS, DIM, generator=g).to(device) for _ in range(3)]
    return {"points": points, "image_id": image_id, "qkv": qkv,
            "grad_out": torch.randn(T, HEADS, DIM, generator=g).to(device)}


def _calls(x: dict, backend: str) -> dict[str, Callable[[], object]]:
    """The timed calls, by case name; ``backend`` is a resolved name (not "auto")."""
    grid = cdo.build_grid(x["points"], x["image_id"], **GRID, backend=backend)
    q, k, v = x["qkv"]
    leaves = [t.detach().requires_grad_(True) for t in (q, k, v)]
    go = x["grad_out"]
    scale = DIM**-0.5
    return {
        "build_grid": lambda: cdo.build_grid(x["points"], x["image_id"], **GRID,
                                             backend=backend),
        "attention": lambda: cdo.windowed_attention(q, k, v, grid, backend=backend),
        "attention_requires_grad": lambda: cdo.windowed_attention(*leaves, grid,
                                                                  backend=backend),
        "attention_fwd_bwd": lambda: torch.autograd.grad(
            cdo.windowed_attention(*leaves, grid, backend=backend), leaves, go),
        "forward_operator": lambda: custom_ops.windowed_attention_fwd_op(
            q, k, v, *grid.args, scale, backend),
    }


CASES = ["build_grid", "attention", "attention_requires_grad", "attention_fwd_bwd",
         "forward_operator"]


@pytest.mark.parametrize("case", CASES)
def test_overhead_stubbed(benchmark, monkeypatch, case: str) -> None:
    x = _inputs(torch.device("cpu"))
    grid = cdo.build_grid(x["points"], x["image_id"], **GRID, backend="torch")
    stub = _StubKernels(grid, x["qkv"][0])
    monkeypatch.setattr(custom_ops, "kernels", lambda name: stub)
    monkeypatch.setattr(checks, "_reads_values", lambda tensor: False)
    fn = _calls(x, "torch")[case]
    benchmark.extra_info.update(kind="stubbed", tokens=T, heads=HEADS, head_dim=DIM)
    benchmark.pedantic(fn, rounds=ROUNDS, iterations=ITERATIONS, warmup_rounds=2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("backend", ["cuda", "triton"])
def test_overhead_cuda(benchmark, backend: str, case: str) -> None:
    device = torch.device("cuda")
    reason = cdo.backend_unavailable_reason(backend, device)
    if reason is not None:
        pytest.skip(reason)
    fn = _calls(_inputs(device), backend)[case]
    fn()
    torch.cuda.synchronize()
    benchmark.extra_info.update(kind="cuda", tokens=T, heads=HEADS, head_dim=DIM)
    benchmark.pedantic(fn, rounds=ROUNDS, iterations=ITERATIONS, warmup_rounds=2)
