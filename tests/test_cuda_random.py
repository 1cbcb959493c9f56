"""The C++/CUDA backend on random small problems with odd grids (tests/helpers.py
``random_small_problem``: 0-300 tokens, 1-360 columns, windows wider than the grid, 1-3
frames, NaN/Inf/on-axis points, masked tokens, a fixed h_range now and then).

Every kernel function against the torch reference on the CPU: cells exactly (a column step
only at a bin edge, as in test_cuda_backend.py), then on the reference's cells the order,
offsets, maximum occupancy and neighbour lists exactly, the warp-level attention in float64
and float32, and the tiled tensor-core forward and backward (the raw tiled ops; bfloat16,
C = 16). The rigs and docs/spec.md's low-precision rule (section 4) are tested in
test_cuda_backend.py and test_cuda_tiled.py; here the grids are what is odd, so the tiled
check is structural: the lse of every query (which a missing or extra candidate moves by its
probability) within 1e-3 of the float64 reference on the same bf16 inputs, and output and
gradients within 2e-2 (Frobenius, relative). Skips and failures as test_cuda_backend.py's.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from crossdepth_ops.backends import cuda as cuda_backend
from crossdepth_ops.backends import torch_ref

from .helpers import assert_rel_close, random_small_problem
from .test_cuda_backend import CUDA_MARKS, DEV, _assert_cells_match, require_extension

pytestmark = CUDA_MARKS


@pytest.fixture(autouse=True, scope="module")
def _extension_loaded() -> None:
    require_extension()

SEEDS = range(24)


def _reference_grid(seed: int):
    """(problem, cpu grid arguments, cuda grid arguments) with the cells checked."""
    c = random_small_problem(seed)
    args = tuple(
        c[key] for key in ("points", "frame_id", "valid", "h_range", "n_frames", "n_theta", "n_h")
    )
    ref_cell, ref_range = torch_ref.cylinder_bin(*args)
    got_cell, got_range = cuda_backend.cylinder_bin(
        *(a.to(DEV) if isinstance(a, Tensor) else a for a in args)
    )
    _assert_cells_match(got_cell, ref_cell, c["points"], c["n_theta"])
    torch.testing.assert_close(got_range.cpu(), ref_range, rtol=1e-12, atol=0.0)
    n_cells = c["n_frames"] * c["n_h"] * c["n_theta"]
    ref_sort = torch_ref.bucket_sort(ref_cell, n_cells)
    got_sort = cuda_backend.bucket_sort(ref_cell.to(DEV), n_cells)
    for name, g, r in zip(("order", "offsets", "max_occupancy"), got_sort, ref_sort, strict=True):
        assert torch.equal(g.cpu(), r), name
    tail = (c["n_theta"], c["n_h"], c["window"], c["exclude_same_image"])
    cpu = (ref_cell, c["image_id"], ref_sort[0], ref_sort[1], *tail)
    cuda = tuple(a.to(DEV) if isinstance(a, Tensor) else a for a in cpu)
    return c, cpu, cuda


def _inputs(n: int, heads: int, dim: int, seed: int) -> list[Tensor]:
    g = torch.Generator().manual_seed(1000 + seed)
    return [torch.randn(n, heads, dim, generator=g, dtype=torch.float64) for _ in range(4)]


@pytest.mark.parametrize("seed", SEEDS)
def test_random_small_problems_match_reference(seed):
    c, cpu, cuda = _reference_grid(seed)
    ref_lists = torch_ref.window_neighbors(*cpu)
    got_lists = cuda_backend.window_neighbors(*cuda)
    assert torch.equal(got_lists[0].cpu(), ref_lists[0])
    assert torch.equal(got_lists[1].cpu(), ref_lists[1])

    n, heads, dim = c["points"].shape[0], c["n_heads"], c["head_dim"]
    q, k, v, go = _inputs(n, heads, dim, seed)
    scale = dim**-0.5
    ref_out, ref_lse = torch_ref.windowed_attention_fwd(q, k, v, *cpu, scale)
    ref_grads = torch_ref.windowed_attention_bwd(go, q, k, v, ref_out, ref_lse, *cpu, scale)
    finite = torch.isfinite(ref_lse)
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 1e-5)):
        qd, kd, vd, god = (t.to(DEV, dtype) for t in (q, k, v, go))
        out, lse = cuda_backend.windowed_attention_fwd(qd, kd, vd, *cuda, scale)
        assert_rel_close(out, ref_out, tol, f"{dtype} out", scale=v)
        assert torch.equal(torch.isfinite(lse).cpu(), finite), f"{dtype} lse finiteness"
        assert_rel_close(
            lse.cpu()[finite], ref_lse[finite], tol, f"{dtype} lse", scale=ref_lse[finite]
        )
        grads = cuda_backend.windowed_attention_bwd(god, qd, kd, vd, out, lse, *cuda, scale)
        for name, g_, r in zip(("dq", "dk", "dv"), grads, ref_grads, strict=True):
            assert_rel_close(g_, r, tol, f"{dtype} {name}", scale=go)


@pytest.mark.parametrize("seed", SEEDS)
def test_random_small_problems_tiled(seed):
    """The tiled kernels (the raw tiled ops, their automatic layout) on the odd grids."""
    if torch.cuda.get_device_capability(DEV) < (8, 0):
        pytest.skip("the tiled kernels need compute capability >= 8.0")
    fwd = torch.ops.crossdepth_ops.cuda_windowed_attention_fwd_tiled
    bwd = torch.ops.crossdepth_ops.cuda_windowed_attention_bwd_tiled
    c, cpu, cuda = _reference_grid(seed)
    n, heads, dim = c["points"].shape[0], 2, 16
    q, k, v, go = (t.to(torch.bfloat16) for t in _inputs(n, heads, dim, seed))
    scale = dim**-0.5
    q64, k64, v64, go64 = (t.double() for t in (q, k, v, go))
    ref_out, ref_lse = torch_ref.windowed_attention_fwd(q64, k64, v64, *cpu, scale)
    ref_grads = torch_ref.windowed_attention_bwd(go64, q64, k64, v64, ref_out, ref_lse, *cpu, scale)
    qd, kd, vd, god = (t.to(DEV) for t in (q, k, v, go))
    out, lse = fwd(qd, kd, vd, *cuda, scale)
    finite = torch.isfinite(ref_lse)
    assert torch.equal(torch.isfinite(lse).cpu(), finite), "lse finiteness"
    lse_err = (lse.cpu().double()[finite] - ref_lse[finite]).abs()
    assert lse_err.numel() == 0 or lse_err.max().item() <= 1e-3, "lse: a candidate set differs"
    assert_rel_close(out, ref_out, 2e-2, "out", scale=v64)
    empty = ~finite.any(1)
    assert not out.cpu()[empty].any(), "queries without candidates must give 0"
    grads = bwd(god, qd, kd, vd, out, lse, *cuda, scale)
    for name, g_, r in zip(("dq", "dk", "dv"), grads, ref_grads, strict=True):
        assert_rel_close(g_, r, 2e-2, name, scale=go64)
    again = bwd(god, qd, kd, vd, out, lse, *cuda, scale)
    assert all(torch.equal(a, b) for a, b in zip(again, grads, strict=True)), "not bit-identical"
