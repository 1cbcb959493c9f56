"""Host time of the public API's Python layers, with the kernels stubbed out.

    python scripts/host_overhead.py [--iters N]

Runs the paper config's public pipeline (build_grid + windowed_attention + torch.autograd.grad)
on the CPU with every backend call replaced by a stub that returns precomputed outputs, and
the CPU-only value checks switched off (they never run on CUDA tensors), so what is left is
the host time a GPU call pays in Python, the custom-op layer and autograd before any kernel
launch. Prints the best of 5 means, in microseconds per call, for each piece.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

import crossdepth_ops as cdo
import crossdepth_ops.ops.custom_ops as custom_ops
from crossdepth_ops import checks
from crossdepth_ops.ops import registry
from crossdepth_ops.rigs import make_rig

HEADS, DIM = 8, 48


def best_mean_us(fn: Callable[[], object], iters: int) -> float:
    for _ in range(iters // 10):
        fn()
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(iters):
            fn()
        best = min(best, (time.perf_counter() - start) / iters * 1e6)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=2000)
    args = parser.parse_args()

    points, image_id, frame_id = make_rig("paper", seed=0).packed()
    t = points.shape[0]
    q, k, v = (torch.randn(t, HEADS, DIM) for _ in range(3))
    grad_out = torch.randn_like(q)
    real = registry.kernels("torch")
    grid = cdo.build_grid(points, image_id, n_frames=1, backend="torch")
    geo = (grid.cell, grid.image_id, grid.order, grid.offsets, 360, 128, 5, True, DIM**-0.5)
    out, lse = real.windowed_attention_fwd(q, k, v, *geo)
    binned = real.cylinder_bin(points, frame_id, torch.ones(t, dtype=torch.bool), None, 1,
                               360, 128)
    sorted_ = real.bucket_sort(binned[0], 360 * 128)
    grads = (q.clone(), k.clone(), v.clone())

    class Stub:
        def cylinder_bin(self, *a: object) -> tuple[torch.Tensor, torch.Tensor]:
            return binned

        def bucket_sort(self, *a: object) -> tuple[torch.Tensor, ...]:
            return sorted_

        def windowed_attention_fwd(self, *a: object) -> tuple[torch.Tensor, torch.Tensor]:
            return out, lse

        def windowed_attention_bwd(self, *a: object) -> tuple[torch.Tensor, ...]:
            return grads

    stub = Stub()
    custom_ops.kernels = lambda name: stub  # type: ignore[assignment]
    checks._reads_values = lambda tensor: False  # type: ignore[assignment]
    leaves = [x.detach().requires_grad_(True) for x in (q, k, v)]

    class Bare(torch.autograd.Function):
        @staticmethod
        def forward(ctx, a, b, c):  # noqa: ANN001, ANN205
            return out

        @staticmethod
        def backward(ctx, g):  # noqa: ANN001, ANN205
            return grads

    def build() -> None:
        cdo.build_grid(points, image_id, n_frames=1, backend="torch")

    def attention() -> None:
        cdo.windowed_attention(q, k, v, grid, backend="torch")

    def attention_grad() -> None:
        o = cdo.windowed_attention(*leaves, grid, backend="torch")
        torch.autograd.grad(o, leaves, grad_out)

    def public_pipeline() -> None:
        a, b, c = (x.detach().requires_grad_(True) for x in (q, k, v))
        g = cdo.build_grid(points, image_id, n_frames=1, backend="torch")
        o = cdo.windowed_attention(a, b, c, g, backend="torch")
        torch.autograd.grad(o, (a, b, c), grad_out)

    def bare_autograd() -> None:
        torch.autograd.grad(Bare.apply(*leaves), leaves, grad_out)

    for fn in (build, attention, attention_grad, public_pipeline, bare_autograd):
        print(f"{fn.__name__:16s} {best_mean_us(fn, args.iters):7.1f} us")


if __name__ == "__main__":
    main()
