"""The public API on CUDA: without host synchronisation, every documented call pattern of
build_grid and the attention (forward and backward) under
``torch.cuda.set_sync_debug_mode("error")``, captured in a CUDA graph and replayed with new
values equal to eager bit for bit; torch.compile(fullgraph=True) in the default,
reduce-overhead and max-autotune modes equal to eager (docs/spec.md sections 4 and 6).
GPU only."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

import crossdepth_ops as cdo

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

DEV = torch.device("cuda")
B, N, HP, WP = 2, 3, 6, 10  # frames, images, token rows and columns per image
T = B * N * HP * WP
GRID = {"n_theta": 36, "n_h": 8, "window": 5}
HEADS, DIM = 2, 16


def _backend_or_skip(name: str) -> str:
    reason = cdo.backend_unavailable_reason(name, DEV)
    if reason is not None:
        pytest.skip(reason)
    return name


def _inputs(seed: int) -> dict[str, torch.Tensor]:
    """Point maps and their packed form, a validity mask, q, k, v and grad_out."""
    g = torch.Generator(device=DEV).manual_seed(seed)
    maps = torch.randn(B, N, HP, WP, 3, generator=g, device=DEV) * 5
    ids = torch.arange(T, device=DEV)
    return {
        "maps": maps,
        "points": maps.reshape(-1, 3),
        "image_id": (ids // (HP * WP)) % N,
        "frame_id": ids // (N * HP * WP),
        "valid": torch.rand(B, N, HP, WP, generator=g, device=DEV) > 0.1,
        "h_range": torch.tensor([-1.0, 1.0], device=DEV),
        **{name: torch.randn(T, HEADS, DIM, generator=g, device=DEV)
           for name in ("q", "k", "v", "grad_out")},
    }


# The documented call patterns of build_grid (docs/spec.md section 6), none of which reads the
# device on the host: packed points without frame ids (the default), point maps (with and
# without a mask), frame ids with n_frames, a fixed h_range.
PATTERNS: dict[str, Callable[..., cdo.CylinderGrid]] = {
    "packed": lambda x, b: cdo.build_grid(x["points"], x["image_id"], **GRID, backend=b),
    "point_maps": lambda x, b: cdo.build_grid(x["maps"], **GRID, backend=b),
    "point_maps_valid": lambda x, b: cdo.build_grid(
        x["maps"], valid=x["valid"], **GRID, backend=b),
    "frame_id_n_frames": lambda x, b: cdo.build_grid(
        x["points"], x["image_id"], frame_id=x["frame_id"], n_frames=B, **GRID, backend=b),
    "h_range": lambda x, b: cdo.build_grid(
        x["maps"], h_range=x["h_range"], **GRID, backend=b),
}


def _pipeline(x: dict[str, torch.Tensor], pattern: str, backend: str) -> tuple[torch.Tensor, ...]:
    """Grid, attention forward and backward through the public functions."""
    grid = PATTERNS[pattern](x, backend)
    q, k, v = (x[n].detach().requires_grad_(True) for n in ("q", "k", "v"))
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=backend)
    grads = torch.autograd.grad(out, (q, k, v), x["grad_out"])
    return grid.cell, grid.order, grid.offsets, grid.h_range, out, lse, *grads


@pytest.mark.parametrize("pattern", list(PATTERNS))
@pytest.mark.parametrize("backend", ["auto", "cuda", "triton", "warp", "torch"])
def test_grid_build_does_not_synchronise(backend, pattern):
    backend = _backend_or_skip(backend)
    x = _inputs(0)
    PATTERNS[pattern](x, backend)  # warm-up: module loading, compilation
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        grid = PATTERNS[pattern](x, backend)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert grid.n_tokens == T


@pytest.mark.parametrize("pattern", list(PATTERNS))
@pytest.mark.parametrize("backend", ["auto", "cuda", "triton", "warp"])
def test_pipeline_does_not_synchronise(backend, pattern):
    backend = _backend_or_skip(backend)
    x = _inputs(1)
    _pipeline(x, pattern, backend)  # warm-up
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        _pipeline(x, pattern, backend)
    finally:
        torch.cuda.set_sync_debug_mode(0)


@pytest.mark.parametrize("pattern", list(PATTERNS))
@pytest.mark.parametrize("backend", ["auto", "cuda", "triton", "warp"])
def test_captured_pipeline_replays_new_values_like_eager(backend, pattern):
    backend = _backend_or_skip(backend)
    static = _inputs(2)
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(2):  # warm-up outside the capture, as torch.cuda.graph asks
            _pipeline(static, pattern, backend)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = _pipeline(static, pattern, backend)
    for seed in (3, 4):  # new cells (new points) and new q, k, v, grad_out
        fresh = _inputs(seed)
        for name, tensor in static.items():
            tensor.copy_(fresh[name])
        graph.replay()
        eager = _pipeline(fresh, pattern, backend)
        for got, ref in zip(captured, eager, strict=True):
            assert torch.equal(got, ref)


def test_frame_ids_without_n_frames_fail_clearly_under_capture():
    x = _inputs(5)
    graph = torch.cuda.CUDAGraph()
    with pytest.raises(RuntimeError, match="pass n_frames="):  # noqa: PT012
        with torch.cuda.graph(graph):
            cdo.build_grid(x["points"], x["image_id"], frame_id=x["frame_id"], **GRID)
    # Outside a capture the same call reads max(frame_id) + 1 on the host, as documented.
    assert cdo.build_grid(x["points"], x["image_id"], frame_id=x["frame_id"], **GRID).n_frames == B


class _GridAndAttention(torch.nn.Module):
    """The documented default path: build the grid from packed points, attend."""

    def __init__(self, backend: str) -> None:
        super().__init__()
        self.backend = backend

    def forward(self, points, image_id, q, k, v):
        grid = cdo.build_grid(points, image_id, **GRID, backend=self.backend)
        return cdo.windowed_attention(q, k, v, grid, backend=self.backend)


@pytest.mark.parametrize("mode", ["default", "reduce-overhead", "max-autotune"])
@pytest.mark.parametrize("backend", ["auto", "cuda", "triton"])
def test_compiled_module_matches_eager(backend, mode):
    backend = _backend_or_skip(backend)
    model = _GridAndAttention(backend)
    compiled = torch.compile(model, fullgraph=True, mode=mode)
    for seed in (6, 7):  # a second call replays (reduce-overhead: the CUDA graph)
        x = _inputs(seed)
        leaves = [x[n].detach().requires_grad_(True) for n in ("q", "k", "v")]
        eager = model(x["points"], x["image_id"], *leaves)
        eager_grads = torch.autograd.grad(eager, leaves, x["grad_out"])
        got = compiled(x["points"], x["image_id"], *leaves)
        grads = torch.autograd.grad(got, leaves, x["grad_out"])
        torch.testing.assert_close(got, eager, rtol=1e-5, atol=1e-6)
        for a, b in zip(grads, eager_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
