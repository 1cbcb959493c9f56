"""The custom ops: opcheck, fake tensors, torch.compile, build_grid from point maps."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.ops import custom_ops

from .helpers import grid_args, random_rig_grid


def test_opcheck_cylinder_bin(cpu_backend):
    pts = torch.randn(200, 3, dtype=torch.float64)
    frame = torch.randint(0, 2, (200,))
    valid = torch.rand(200) > 0.2
    torch.library.opcheck(
        custom_ops.cylinder_bin_op, (pts, frame, valid, None, 2, 36, 8, cpu_backend)
    )
    torch.library.opcheck(
        custom_ops.cylinder_bin_op,
        (pts, frame, valid, torch.tensor([[-1.0, 1.0]] * 2).double(), 2, 36, 8, cpu_backend),
    )


def test_opcheck_bucket_sort(cpu_backend):
    cell = torch.randint(-1, 50, (300,))
    torch.library.opcheck(custom_ops.bucket_sort_op, (cell, 50, cpu_backend))


def test_opcheck_window_neighbors(cpu_backend):
    grid = random_rig_grid(200, 3, 1, backend=cpu_backend)
    torch.library.opcheck(custom_ops.window_neighbors_op, (*grid_args(grid), cpu_backend))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck_windowed_attention(cpu_backend, dtype):
    grid = random_rig_grid(150, 3, 2, backend=cpu_backend)
    q, k, v = (torch.randn(150, 2, 4, dtype=dtype, requires_grad=True) for _ in range(3))
    args = (q, k, v, *grid_args(grid), 0.5, cpu_backend)
    torch.library.opcheck(custom_ops.windowed_attention_op, args)
    out, lse = custom_ops.windowed_attention_op(*args)
    torch.library.opcheck(
        custom_ops.windowed_attention_backward_op,
        (
            torch.randn_like(out),
            q.detach(),
            k.detach(),
            v.detach(),
            out.detach(),
            lse,
            *grid_args(grid),
            0.5,
            cpu_backend,
        ),
    )


class _Pipeline(torch.nn.Module):
    def __init__(self, backend: str):
        super().__init__()
        self.backend = backend
        self.proj = torch.nn.Linear(8, 3 * 8)

    def forward(self, points, image_id, x):
        grid = cdo.build_grid(points, image_id, n_theta=24, n_h=6, n_frames=1, backend=self.backend)
        q, k, v = self.proj(x).reshape(x.shape[0], 3, 2, 4).unbind(1)
        return cdo.windowed_attention(q, k, v, grid, backend=self.backend)


def test_torch_compile_fullgraph(cpu_backend):
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(300, 3, generator=g) * 4
    img = torch.randint(0, 3, (300,), generator=g)
    x = torch.randn(300, 8, generator=g, requires_grad=True)
    model = _Pipeline(cpu_backend)
    eager = model(pts, img, x)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    out = compiled(pts, img, x)
    torch.testing.assert_close(out, eager)
    out.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_build_grid_from_point_maps_packs_b_n_i_j(cpu_backend):
    maps = torch.randn(2, 3, 4, 5, 3, dtype=torch.float64)
    grid = cdo.build_grid(maps, n_theta=12, n_h=4, backend=cpu_backend)
    assert grid.n_frames == 2 and grid.n_tokens == 120
    assert grid.image_id.reshape(2, 3, 20)[:, :, 0].tolist() == [[0, 1, 2], [0, 1, 2]]
    assert grid.frame_id.reshape(2, 60)[:, 0].tolist() == [0, 1]
    packed = cdo.build_grid(
        maps.reshape(-1, 3),
        grid.image_id,
        frame_id=grid.frame_id,
        n_theta=12,
        n_h=4,
        backend=cpu_backend,
    )
    assert torch.equal(packed.cell, grid.cell) and torch.equal(packed.order, grid.order)


def test_grid_fields(cpu_backend):
    grid = random_rig_grid(100, 3, 3, n_frames=2, backend=cpu_backend)
    assert grid.n_cells == 2 * grid.n_h * grid.n_theta
    assert grid.offsets.shape == (grid.n_cells + 1,)
    assert grid.max_occupancy.dim() == 0
    assert int(grid.max_occupancy) == int(grid.offsets.diff().max())
    assert torch.equal(grid.valid, grid.cell >= 0)
    assert grid.h_range.shape == (2, 2)


def _public_fwd_bwd(backend: str, seed: int) -> tuple[torch.Tensor, ...]:
    """Grid, attention output and gradients through the public functions."""
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(300, 3, generator=g, dtype=torch.float64) * 3
    image_id = torch.randint(0, 3, (300,), generator=g)
    grid = cdo.build_grid(points, image_id, n_theta=24, n_h=6, backend=backend)
    q, k, v = (
        torch.randn(300, 2, 8, generator=g, dtype=torch.float64, requires_grad=True)
        for _ in range(3)
    )
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=backend)
    grads = torch.autograd.grad(out, (q, k, v), torch.randn(out.shape, generator=g,
                                                              dtype=out.dtype))
    return grid.cell, grid.order, grid.offsets, grid.h_range, out, lse, *grads


def test_plain_eager_path_is_bit_identical_to_the_custom_ops(cpu_backend, monkeypatch):
    """The public functions' direct eager path (no custom-op layer) and the custom ops give
    the same grid, outputs and gradients, bit for bit."""
    direct = _public_fwd_bwd(cpu_backend, 3)
    monkeypatch.setattr(custom_ops, "plain_eager", lambda *tensors: False)
    through_ops = _public_fwd_bwd(cpu_backend, 3)
    for a, b in zip(direct, through_ops, strict=True):
        assert torch.equal(a, b)


def test_plain_eager_only_without_modes_tracing_or_subclasses():
    t = torch.zeros(3)
    assert custom_ops.plain_eager(t, None, torch.nn.Parameter(torch.zeros(2)))
    assert not custom_ops.plain_eager(torch.zeros(3, device="meta"))
    with torch.device("cpu"):  # a torch function mode
        assert not custom_ops.plain_eager(t)
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        assert not custom_ops.plain_eager(t)
        fake = mode.from_tensor(t)
    assert not custom_ops.plain_eager(fake)
    seen = []

    @torch.compile(backend="eager", fullgraph=True)
    def traced(x):
        seen.append(custom_ops.plain_eager(x))
        return x + 1

    traced(t)
    assert seen == [False]
    inside = []

    def loss(x):
        inside.append(custom_ops.plain_eager(x))
        return x.sum()

    torch.func.grad(loss)(t)
    assert inside == [False]


def test_public_attention_without_grad_takes_no_autograd_node(cpu_backend):
    grid = random_rig_grid(120, 3, 1, backend=cpu_backend)
    q, k, v = (torch.randn(120, 2, 4, dtype=torch.float64) for _ in range(3))
    out = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
    assert out.grad_fn is None
    q.requires_grad_(True)
    with torch.no_grad():
        assert cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).grad_fn is None
    assert cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).grad_fn is not None
