"""CylinderGrid as a value: its grid arguments, pytree flattening, .to(), torch.save and
torch.load(weights_only=True), torch.export (dynamic frames and tokens) and torch.compile
with a grid argument (docs/spec.md section 6)."""

from __future__ import annotations

import io

import pytest
import torch
import torch.utils._pytree as pytree
from torch.export import Dim

import crossdepth_ops as cdo
from crossdepth_ops.grid import GridArgs

from .helpers import random_rig_grid

N, HP, WP = 3, 4, 5  # images and token rows, columns of the point maps below


def _fields(grid: cdo.CylinderGrid) -> list:
    return [getattr(grid, name) for name in grid.__dataclass_fields__]


def _assert_same_grid(a: cdo.CylinderGrid, b: cdo.CylinderGrid) -> None:
    for x, y in zip(_fields(a), _fields(b), strict=True):
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and torch.equal(x, y)
        else:
            assert x == y


def test_grid_args_are_the_kernels_grid_arguments():
    grid = random_rig_grid(80, 3, 0, n_frames=2)
    args = grid.args
    assert isinstance(args, GridArgs)
    assert args.cell is grid.cell and args.offsets is grid.offsets
    assert (args.n_theta, args.n_h, args.window, args.exclude_same_image) == (
        grid.n_theta, grid.n_h, grid.window, grid.exclude_same_image)
    assert len(args) == 8


def test_grid_is_a_pytree_node():
    grid = random_rig_grid(80, 3, 1, n_frames=2)
    leaves, spec = pytree.tree_flatten(grid)
    assert sum(isinstance(x, torch.Tensor) for x in leaves) == 7
    _assert_same_grid(pytree.tree_unflatten(leaves, spec), grid)
    doubled = pytree.tree_map_only(torch.Tensor, lambda t: t * 2, grid)
    assert isinstance(doubled, cdo.CylinderGrid) and torch.equal(doubled.order, grid.order * 2)


def test_to_moves_every_tensor():
    grid = random_rig_grid(50, 3, 2)
    assert grid.to("cpu") is grid
    moved = grid.to("meta")
    assert moved.device == torch.device("meta")
    assert all(t.device.type == "meta" for t in _fields(moved) if isinstance(t, torch.Tensor))
    assert (moved.n_theta, moved.n_frames, moved.window) == (grid.n_theta, 1, grid.window)


def test_save_and_load_with_weights_only():
    grid = random_rig_grid(60, 3, 3, n_frames=2)
    buffer = io.BytesIO()
    torch.save({"grid": grid}, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)["grid"]
    assert isinstance(loaded, cdo.CylinderGrid)
    _assert_same_grid(loaded, grid)


class _FromPointMaps(torch.nn.Module):
    def forward(self, maps, q, k, v):
        grid = cdo.build_grid(maps, n_theta=24, n_h=6, backend="torch")
        return cdo.windowed_attention(q, k, v, grid, backend="torch")


class _FromPackedPoints(torch.nn.Module):
    def forward(self, points, image_id, q, k, v):
        grid = cdo.build_grid(points, image_id, n_theta=24, n_h=6, backend="torch")
        return cdo.windowed_attention(q, k, v, grid, backend="torch"), grid


class _WithGrid(torch.nn.Module):
    def forward(self, grid, q, k, v):
        return cdo.windowed_attention(q, k, v, grid, backend="torch")


def _qkv(n_tokens: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(n_tokens, 2, 4, generator=g) for _ in range(3))


def _maps(b: int, seed: int) -> torch.Tensor:
    return torch.randn(b, N, HP, WP, 3, generator=torch.Generator().manual_seed(seed)) * 4


def test_export_with_a_dynamic_number_of_frames():
    b = Dim("b", min=1, max=64)
    tokens = {0: b * (N * HP * WP)}
    model = _FromPointMaps()
    ep = torch.export.export(
        model, (_maps(2, 0), *_qkv(2 * N * HP * WP, 1)),
        dynamic_shapes=({0: b}, tokens, tokens, tokens),
    )
    for frames in (1, 3):
        args = (_maps(frames, frames), *_qkv(frames * N * HP * WP, frames))
        assert torch.equal(ep.module()(*args), model(*args))


def test_export_with_a_dynamic_token_count_returns_the_grid():
    t = Dim("t", min=2, max=4096)
    model = _FromPackedPoints()
    g = torch.Generator().manual_seed(5)

    def inputs(n: int) -> tuple[torch.Tensor, ...]:
        points = torch.randn(n, 3, generator=g) * 4
        return (points, torch.randint(0, 3, (n,), generator=g), *_qkv(n, n))

    ep = torch.export.export(model, inputs(90), dynamic_shapes=({0: t},) * 5)
    args = inputs(130)
    out, grid = ep.module()(*args)
    ref_out, ref_grid = model(*args)
    assert isinstance(grid, cdo.CylinderGrid)
    assert torch.equal(out, ref_out)
    _assert_same_grid(grid, ref_grid)


def test_export_with_a_grid_argument():
    grid = random_rig_grid(70, 3, 6)
    q, k, v = _qkv(70, 6)
    model = _WithGrid()
    ep = torch.export.export(model, (grid, q, k, v))
    other = random_rig_grid(70, 3, 7)
    assert torch.equal(ep.module()(other, q, k, v), model(other, q, k, v))


@pytest.mark.parametrize("dynamic", [False, True])
def test_compile_with_a_grid_argument(cpu_backend, dynamic):
    model = torch.compile(
        lambda grid, q, k, v: cdo.windowed_attention(q, k, v, grid, backend=cpu_backend),
        fullgraph=True, backend="aot_eager", dynamic=dynamic,
    )
    for n in (70, 90):
        grid = random_rig_grid(n, 3, n, backend=cpu_backend)
        q, k, v = _qkv(n, n)
        ref = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
        assert torch.equal(model(grid, q, k, v), ref)
