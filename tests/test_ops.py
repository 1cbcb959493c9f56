"""The crossdepth_ops:: operators: opcheck, fake tensors, torch.compile, the one call path,
the CUDA extension's fake kernels, build_grid from point maps."""

from __future__ import annotations

import pathlib
import re

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.backends import torch_ref
from crossdepth_ops.ops import custom_ops

from .helpers import grid_args, random_rig_grid

ROOT = pathlib.Path(__file__).resolve().parents[1]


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
    args = (q, k, v, *grid.args, 0.5, cpu_backend)
    torch.library.opcheck(custom_ops.windowed_attention_fwd_op, args)
    out, lse = custom_ops.windowed_attention_fwd_op(*args)
    assert not out.requires_grad  # the operator itself records no graph
    bwd_args = (torch.randn_like(out), q, k, v, out, lse, *grid.args, 0.5, cpu_backend)
    torch.library.opcheck(custom_ops.windowed_attention_bwd_op, bwd_args)


def test_the_autograd_function_gives_the_operators_outputs(cpu_backend):
    """Public forward and backward equal the two operators called directly, bit for bit."""
    grid = random_rig_grid(150, 3, 4, backend=cpu_backend)
    g = torch.Generator().manual_seed(4)
    q, k, v = (torch.randn(150, 2, 8, generator=g, dtype=torch.float64) for _ in range(3))
    go = torch.randn(150, 2, 8, generator=g, dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
    out, lse = cdo.windowed_attention(*leaves, grid, scale=0.3, return_lse=True,
                                      backend=cpu_backend)
    grads = torch.autograd.grad(out, leaves, go)
    ref_out, ref_lse = custom_ops.windowed_attention_fwd_op(q, k, v, *grid.args, 0.3,
                                                            cpu_backend)
    ref_grads = custom_ops.windowed_attention_bwd_op(go, q, k, v, ref_out, ref_lse,
                                                     *grid.args, 0.3, cpu_backend)
    assert torch.equal(out, ref_out) and torch.equal(lse, ref_lse)
    for a, b in zip(grads, ref_grads, strict=True):
        assert torch.equal(a, b)
    no_grad = cdo.windowed_attention(q, k, v, grid, scale=0.3, backend=cpu_backend)
    assert torch.equal(no_grad, ref_out)


class _Pipeline(torch.nn.Module):
    def __init__(self, backend: str):
        super().__init__()
        self.backend = backend
        self.proj = torch.nn.Linear(8, 3 * 8)

    def forward(self, points, image_id, x):
        grid = cdo.build_grid(points, image_id, n_theta=24, n_h=6, backend=self.backend)
        q, k, v = self.proj(x).reshape(x.shape[0], 3, 2, 4).unbind(1)
        return cdo.windowed_attention(q, k, v, grid, backend=self.backend)


def test_torch_compile_fullgraph(cpu_backend):
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(300, 3, generator=g) * 4
    img = torch.randint(0, 3, (300,), generator=g)
    x = torch.randn(300, 8, generator=g, requires_grad=True)
    go = torch.randn(300, 2, 4, generator=g)
    model = _Pipeline(cpu_backend)
    eager = model(pts, img, x)
    (eager_grad,) = torch.autograd.grad(eager, x, go)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    out = compiled(pts, img, x)
    (grad,) = torch.autograd.grad(out, x, go)
    torch.testing.assert_close(out, eager, rtol=0, atol=0)
    torch.testing.assert_close(grad, eager_grad, rtol=0, atol=0)
    assert eager_grad.abs().sum() > 0


def test_public_attention_without_grad_takes_no_autograd_node(cpu_backend):
    grid = random_rig_grid(120, 3, 1, backend=cpu_backend)
    q, k, v = (torch.randn(120, 2, 4, dtype=torch.float64) for _ in range(3))
    out = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
    assert out.grad_fn is None
    q.requires_grad_(True)
    with torch.no_grad():
        assert cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).grad_fn is None
    assert cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).grad_fn is not None


def test_no_private_torch_c_calls_in_the_package():
    hits = [
        f"{path.relative_to(ROOT)}:{n}"
        for path in (ROOT / "crossdepth_ops").rglob("*.py")
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if "torch._C." in line or "from torch._C" in line
    ]
    assert hits == []


def _cuda_schemas() -> dict[str, str]:
    """The cuda_* schemas of csrc/register.cpp, by operator name."""
    text = (ROOT / "csrc" / "register.cpp").read_text()
    schemas = {}
    literal = r'"(?:[^"\\]|\\.)*"'
    for call in re.findall(rf"m\.def\(\s*((?:{literal}\s*)+)", text):
        parts = re.findall(r'"((?:[^"\\]|\\.)*)"', call)
        schema = "".join(parts).replace('\\"', '"')
        schemas[schema.split("(", 1)[0]] = schema
    return schemas


# Arguments of each kernel function of docs/backends.md (the schemas may add defaulted ones).
_CONTRACT_ARGS = {
    "cuda_cylinder_bin": 7,
    "cuda_bucket_sort": 2,
    "cuda_window_neighbors": 8,
    "cuda_windowed_attention_fwd": 12,
    "cuda_windowed_attention_bwd": 15,
}


def _reference_kernel(name: str):
    fn = getattr(torch_ref, name.removeprefix("cuda_"))
    n_args = _CONTRACT_ARGS[name]
    return lambda *args: fn(*args[:n_args])


def test_cuda_fakes_cover_the_extension_schemas():
    schemas = _cuda_schemas()
    assert set(custom_ops.CUDA_FAKES) <= set(schemas)


@pytest.mark.skipif(
    hasattr(torch.ops.crossdepth_ops, "cuda_bucket_sort"),
    reason="the extension is loaded: its own schemas are registered (tested on CUDA)",
)
def test_cuda_fakes_pass_opcheck_with_the_extension_schemas():
    """The fake kernels registered for the extension's operators, checked against the
    extension's own schemas with the torch reference standing in for the CUDA kernels."""
    schemas = _cuda_schemas()
    lib = torch.library.Library("crossdepth_ops", "FRAGMENT")
    try:
        for name in custom_ops.CUDA_FAKES:
            lib.define(schemas[name])
            lib.impl(name, _reference_kernel(name), "CPU")
        registered = custom_ops.register_cuda_fakes(lib)
        assert registered == list(custom_ops.CUDA_FAKES)
        ops = torch.ops.crossdepth_ops
        pts = torch.randn(120, 3, dtype=torch.float64) * 4
        frame = torch.randint(0, 2, (120,))
        valid = torch.ones(120, dtype=torch.bool)
        torch.library.opcheck(ops.cuda_cylinder_bin, (pts, frame, valid, None, 2, 12, 4))
        cell, _ = ops.cuda_cylinder_bin(pts, frame, valid, None, 2, 12, 4)
        torch.library.opcheck(ops.cuda_bucket_sort, (cell, 2 * 12 * 4))
        order, offsets, _ = ops.cuda_bucket_sort(cell, 2 * 12 * 4)
        image_id = torch.randint(0, 3, (120,))
        grid = (cell, image_id, order, offsets, 12, 4, 3, True)
        torch.library.opcheck(ops.cuda_window_neighbors, grid)
        q, k, v = (torch.randn(120, 2, 4, dtype=torch.float64) for _ in range(3))
        torch.library.opcheck(ops.cuda_windowed_attention_fwd, (q, k, v, *grid, 0.5))
        out, lse = ops.cuda_windowed_attention_fwd(q, k, v, *grid, 0.5)
        torch.library.opcheck(
            ops.cuda_windowed_attention_bwd, (torch.randn_like(q), q, k, v, out, lse, *grid, 0.5)
        )
    finally:
        lib._destroy()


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
    assert tuple(grid.args) == grid_args(grid)
