"""The C++/CUDA backend against the pure-torch reference (the oracle), on the GPU.

Every op is compared with ``backend="torch"`` run on the CPU (the attention reference of the
4x rig runs in float64 on the GPU instead): cells, order, offsets and the
neighbour lists exactly (a token may change column only where its continuous angle lies
within 1e-5 relative of a bin edge: atan2 differs by an ulp between libraries), attention
within docs/spec.md's tolerances (section 4). Then the properties the reference cannot show:
gradcheck on the GPU, opcheck on CUDA tensors, bit-exact determinism, no host
synchronisation, CUDA graph capture and replay, torch.compile(fullgraph=True), and the worst
cases (one cell holding every token, T >= 2^24). The tiled tensor-core kernels are
test_cuda_tiled.py's.

Skipped where torch sees no CUDA device (a CPU machine, or a CPU build of torch). With a
device, an extension that is missing or does not load fails every test with its import
error; ``-m "not cuda"`` deselects these tests explicitly.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch
from torch import Tensor

import crossdepth_ops as cdo
from crossdepth_ops.backends import cuda as cuda_backend
from crossdepth_ops.grid import CylinderGrid
from crossdepth_ops.ops import custom_ops
from crossdepth_ops.rigs import make_rig

from .helpers import eager_padded_attention, grid_from_cells, rel_err
from .test_cylinder_bin import extreme_h_cases

DEV = torch.device("cuda")
CUDA_MARKS = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]
pytestmark = CUDA_MARKS

LOW = (torch.float16, torch.bfloat16)
# (config, frames, yaw offset in degrees): the yawed rigs put the theta = +-pi seam inside a
# camera overlap (thousands of seam-crossing pairs at 2x and 4x), so wrap bugs show.
RIGS = [("paper", 1, 0.0), ("2x", 1, 45.0), ("4x", 1, 45.0), ("paper", 4, 45.0)]
RIG_IDS = [f"{c}-{f}f" + (f"-yaw{y:g}" if y else "") for c, f, y in RIGS]


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def require_extension() -> None:
    """Fail (not skip) where a CUDA device is there but the extension did not load."""
    reason = cuda_backend.availability(DEV)
    if reason is not None:
        pytest.fail(reason, pytrace=False)


@pytest.fixture(autouse=True, scope="module")
def _extension_loaded() -> None:
    require_extension()


def _grid_to(grid: CylinderGrid, device: torch.device | str) -> CylinderGrid:
    """The same grid with every tensor on ``device``."""
    moved = {
        f.name: getattr(grid, f.name).to(device)
        for f in dataclasses.fields(grid)
        if isinstance(getattr(grid, f.name), Tensor)
    }
    return dataclasses.replace(grid, **moved)


def _rig_tokens(config: str, n_frames: int, yaw: float = 0.0) -> tuple[Tensor, Tensor, Tensor]:
    return make_rig(config, n_frames=n_frames, seed=3, yaw_offset_deg=yaw).packed()


def _assert_cells_match(cell: Tensor, ref: Tensor, points: Tensor, n_theta: int) -> None:
    """Equal cells, except a column step at a bin edge (within 1e-5 relative of it)."""
    cell, ref, points = cell.cpu(), ref.cpu(), points.double().cpu()
    diff = cell != ref
    if not diff.any():
        return
    assert ((cell[diff] >= 0) & (ref[diff] >= 0)).all(), "validity differs"
    assert torch.equal(cell[diff] // n_theta, ref[diff] // n_theta), "rows differ"
    du = torch.remainder(cell[diff] - ref[diff], n_theta)
    assert ((du == 1) | (du == n_theta - 1)).all(), "columns differ by more than one"
    p = points[diff]
    u_cont = (torch.atan2(p[:, 1], p[:, 0]) + math.pi) * (n_theta / (2 * math.pi))
    edge = u_cont.round()
    assert ((u_cont - edge).abs() <= 1e-5 * edge.abs().clamp(min=1.0)).all(), (
        f"{int(diff.sum())} tokens change column away from a bin edge"
    )


def _qkv(n: int, h: int, c: int, dtype: torch.dtype, seed: int, grad: bool = False):
    g = torch.Generator(device="cuda").manual_seed(seed)
    return [
        torch.randn(n, h, c, generator=g, device=DEV, dtype=dtype).requires_grad_(grad)
        for _ in range(3)
    ]


def _fwd_bwd(q, k, v, grid, go, backend):
    """(out, lse, dq, dk, dv) through the public op."""
    q, k, v = (x.detach().requires_grad_(True) for x in (q, k, v))
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=backend)
    dq, dk, dv = torch.autograd.grad(out, (q, k, v), go)
    return out.detach(), lse, dq, dk, dv


# Elements (rows x slots x H x C) of one padded gather of _eager_lowp: 2^29 keeps the paper,
# 2x and 4-frame rigs in one piece (as before) and cuts the 4x rig (201 slots) into 14.
EAGER_GATHER_ELEMENTS = 1 << 29


def _eager_lowp(q, k, v, grid, go, gather_elements=EAGER_GATHER_ELEMENTS):
    """PyTorch's own eager attention in q's dtype over the grid's padded candidate lists
    (tests/helpers.eager_padded_attention): (out, dq, dk, dv), the low-precision baseline
    docs/spec.md (section 4) measures kernels against."""
    return eager_padded_attention(q, k, v, go, *cdo.window_neighbors(grid, backend="cuda"),
                                  q.shape[-1] ** -0.5, gather_elements)


# ---------------------------------------------------------------------------------------
# cylinder_bin, bucket_sort, window_neighbors: exact against the reference
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(("config", "n_frames", "yaw"), RIGS, ids=RIG_IDS)
def test_grid_ops_match_reference_on_rigs(config, n_frames, yaw, dtype):
    points, image_id, frame_id = _rig_tokens(config, n_frames, yaw)
    points = points.to(dtype)
    n_cells = n_frames * 128 * 360
    cell, h_range = cdo.cylinder_bin(
        points.cuda(), frame_id=frame_id.cuda(), n_frames=n_frames, backend="cuda"
    )
    ref_cell, ref_h = cdo.cylinder_bin(
        points, frame_id=frame_id, n_frames=n_frames, backend="torch"
    )
    assert cell.dtype == torch.int64 and h_range.dtype == dtype
    assert torch.equal(h_range.cpu(), ref_h)
    _assert_cells_match(cell, ref_cell, points, 360)
    # Sort the reference's cells on both backends: the comparison is then exact.
    order, offsets, kmax = cdo.bucket_sort(
        ref_cell.cuda(), n_cells, return_max_occupancy=True, backend="cuda"
    )
    ref_order, ref_offsets, ref_kmax = cdo.bucket_sort(
        ref_cell, n_cells, return_max_occupancy=True, backend="torch"
    )
    assert torch.equal(order.cpu(), ref_order)
    assert torch.equal(offsets.cpu(), ref_offsets)
    assert kmax.device.type == "cuda" and kmax.dim() == 0 and int(kmax) == int(ref_kmax) > 1
    if config != "4x":
        grid = cdo.build_grid(
            points, image_id, frame_id=frame_id, n_frames=n_frames, backend="torch"
        )
        nbr = cdo.window_neighbors(_grid_to(grid, DEV), backend="cuda")
        ref_nbr = cdo.window_neighbors(grid, backend="torch")
        assert ref_nbr[1].numel() > 0
        for got, want in zip(nbr, ref_nbr, strict=True):
            assert torch.equal(got.cpu(), want)


def _edge_points() -> tuple[Tensor, Tensor, Tensor]:
    """Points at the edges: theta = +-pi, exact bin edges, invalid coordinates, two frames."""
    n_theta = 8
    pts = [
        (-1.0, 0.0, 0.5),
        (-1.0, -0.0, 0.5),  # theta = +pi and -pi
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),  # theta = 0, pi/2: bin edges
        (1.0, 1e-9, -1.0),
        (1.0, -1e-9, 1.0),  # just either side of u = n_theta/2
        (float("nan"), 0.0, 0.0),
        (1.0, float("inf"), 0.0),
        (1e-7, 0.0, 1.0),
        (0.0, 0.0, 3.0),  # rho <= 1e-6
        (2.0, 3.0, 1.0),
        (-3.0, 2.0, -2.0),  # valid False (below)
        (5.0, 5.0, 1.0),
        (5.0, 5.0, 1.0),  # frame 1: one h only (degenerate)
    ]
    for j in range(n_theta):  # bin edges all around
        a = -math.pi + 2 * math.pi * j / n_theta
        pts.append((math.cos(a), math.sin(a), 0.25 * j - 1.0))
    points = torch.tensor(pts, dtype=torch.float64)
    frame_id = torch.zeros(len(pts), dtype=torch.int64)
    frame_id[12:14] = 1
    valid = torch.ones(len(pts), dtype=torch.bool)
    valid[10:12] = False
    return points, frame_id, valid


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n_h", [1, 4])
@pytest.mark.parametrize("fixed_range", [False, True])
def test_cylinder_bin_edge_cases(dtype, n_h, fixed_range):
    points, frame_id, valid = _edge_points()
    points = points.to(dtype)
    # Frame 2 has no token: it reports (0, 0). A fixed range clips tokens outside it.
    h_range = torch.tensor([[-0.5, 0.5], [0.0, 1.0], [0.0, 0.0]], dtype=dtype)
    kw = {"frame_id": frame_id, "valid": valid, "n_theta": 8, "n_h": n_h, "n_frames": 3}
    got = cdo.cylinder_bin(
        points.cuda(),
        **{k: x.cuda() if isinstance(x, Tensor) else x for k, x in kw.items()},
        h_range=h_range.cuda() if fixed_range else None,
        backend="cuda",
    )
    ref = cdo.cylinder_bin(points, **kw, h_range=h_range if fixed_range else None, backend="torch")
    assert torch.equal(got[1].cpu(), ref[1])
    _assert_cells_match(got[0], ref[0], points, 8)
    assert (got[0][6:12] == -1).all() and (got[0][[0, 1, 2, 3, 12, 13]] >= 0).all()
    if not fixed_range:
        assert got[1][2].abs().sum() == 0


@pytest.mark.parametrize("case", range(3))
def test_cylinder_bin_extreme_h_stays_on_the_grid(case):
    pts, h_range, expected_v = extreme_h_cases()[case]
    cell, _ = cdo.cylinder_bin(
        pts.to(DEV), n_theta=4, n_h=8,
        h_range=None if h_range is None else h_range.to(DEV), backend="cuda",
    )
    ref, _ = cdo.cylinder_bin(pts, n_theta=4, n_h=8, h_range=h_range, backend="torch")
    assert torch.equal(cell.cpu(), ref)
    assert (cell.cpu() // 4).tolist() == expected_v


def test_cylinder_bin_out_of_range_frame_is_invalid_not_out_of_bounds():
    points = torch.tensor([[1.0, 2.0, 0.5], [2.0, -1.0, 0.1], [1.0, 1.0, 1.0]], device=DEV)
    frame_id = torch.tensor([0, 5, -1], device=DEV)
    valid = torch.ones(3, dtype=torch.bool, device=DEV)
    cell, h_range = cuda_backend.cylinder_bin(points, frame_id, valid, None, 1, 8, 4)
    assert cell.tolist()[1:] == [-1, -1] and cell[0] >= 0
    assert h_range[0, 0] == h_range[0, 1]


@pytest.mark.parametrize(
    "cells",
    [
        [5] * 37,  # every token in one cell
        [-1] * 9,  # no valid token
        [0, 47, -1, 47, 0, 3, -1, 47, 12, 0],  # empty cells between, first and last
        [],  # no token at all
    ],
    ids=["one-cell", "all-invalid", "mixed", "empty"],
)
def test_bucket_sort_edge_cases(cells):
    cell = torch.tensor(cells, dtype=torch.int64)
    got = cdo.bucket_sort(cell.cuda(), 48, return_max_occupancy=True, backend="cuda")
    ref = cdo.bucket_sort(cell, 48, return_max_occupancy=True, backend="torch")
    for g, r in zip(got, ref, strict=True):
        assert torch.equal(g.cpu(), r)


@pytest.mark.parametrize(
    ("n_theta", "n_h", "window", "exclude"),
    [(3, 4, 5, True), (8, 1, 3, True), (8, 3, 5, False), (5, 2, 1, False), (16, 6, 7, True)],
)
def test_window_neighbors_edge_grids(n_theta, n_h, window, exclude):
    # Random cells over two frames (wrap at u = 0 / n_theta - 1, rows clipped at both ends,
    # empty cells, invalid tokens), three images.
    g = torch.Generator().manual_seed(n_theta * 100 + window)
    n = 300
    n_cells = 2 * n_h * n_theta
    cell = torch.randint(-1, n_cells, (n,), generator=g)
    image_id = torch.randint(0, 3, (n,), generator=g)
    order, offsets = cdo.bucket_sort(cell, n_cells, backend="torch")
    args = (image_id, order, offsets, n_theta, n_h, window, exclude)
    ref = custom_ops.window_neighbors_op(cell, *args, "torch")
    got = cuda_backend.window_neighbors(
        cell.cuda(), *[a.cuda() if isinstance(a, Tensor) else a for a in args]
    )
    assert ref[1].numel() > 0
    for g_, r in zip(got, ref, strict=True):
        assert torch.equal(g_.cpu(), r)


# ---------------------------------------------------------------------------------------
# windowed attention: docs/spec.md accuracy
# ---------------------------------------------------------------------------------------
def build_rig_grid(config: str, n_frames: int, yaw: float = 0.0) -> CylinderGrid:
    """The grid of a standard rig (docs/spec.md section 5), yawed by ``yaw`` degrees, built on
    the GPU."""
    points, image_id, frame_id = _rig_tokens(config, n_frames, yaw)
    return cdo.build_grid(
        points.cuda(), image_id.cuda(), frame_id=frame_id.cuda(), n_frames=n_frames, backend="cuda"
    )


@pytest.fixture(scope="module", params=RIGS, ids=RIG_IDS)
def rig_grid(request) -> CylinderGrid:
    return build_rig_grid(*request.param)


# The rigs without the 4x one, whose float64 and dense checks add nothing the float32 and
# per-candidate checks do not show (and take the longest): an indirect parametrization of
# rig_grid.
SMALL_RIGS = pytest.mark.parametrize(
    "rig_grid", [r for r in RIGS if r[0] != "4x"], indirect=True,
    ids=[i for r, i in zip(RIGS, RIG_IDS, strict=True) if r[0] != "4x"],
)


# Above this many tokens the float64 torch reference runs on the GPU (on the CPU it took 36 s
# of the 4x float32 test on an H200's 16 cores).
REFERENCE_ON_GPU_TOKENS = 50_000


def _reference_fwd_bwd(q, k, v, grid, go):
    """Float64 results (on the CPU) of the torch reference, computed on the CPU, or on the
    GPU (the same backend, in float64) for rigs above REFERENCE_ON_GPU_TOKENS tokens."""
    dev = DEV if grid.n_tokens > REFERENCE_ON_GPU_TOKENS else torch.device("cpu")
    ref = _fwd_bwd(
        *(x.double().to(dev) for x in (q, k, v)), _grid_to(grid, dev), go.double().to(dev),
        "torch",
    )
    return tuple(x.cpu() for x in ref)


def _assert_fp_matches_reference(grid: CylinderGrid, dtype: torch.dtype) -> None:
    """out, lse, dq, dk, dv of the public cuda op (8 heads, C = 48) within 1e-5 (float32) or
    1e-12 (float64) of the float64 reference."""
    q, k, v = _qkv(grid.n_tokens, 8, 48, dtype, 1)
    go = torch.randn_like(q)
    got = _fwd_bwd(q, k, v, grid, go, "cuda")
    ref = _reference_fwd_bwd(q, k, v, grid, go)
    assert got[0].dtype == dtype and got[0].is_contiguous()
    assert got[1].dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    finite = torch.isfinite(ref[1])
    assert torch.equal(torch.isfinite(got[1]).cpu(), finite) and finite.any()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for name, g, r in zip(
        ("out", "dq", "dk", "dv"), (got[0], *got[2:]), (ref[0], *ref[2:]), strict=True
    ):
        assert rel_err(g, r) <= tol, name
    assert rel_err(got[1].cpu()[finite], ref[1][finite]) <= tol


def test_attention_float32_matches_reference(rig_grid):
    _assert_fp_matches_reference(rig_grid, torch.float32)


@SMALL_RIGS
def test_attention_float64_matches_reference(rig_grid):
    _assert_fp_matches_reference(rig_grid, torch.float64)


def _assert_public_within_twice_eager(grid: CylinderGrid, dtype: torch.dtype) -> None:
    """out, dq, dk, dv of the public cuda op (8 heads, C = 48, in `dtype`) within 2e-2 of the
    float64 reference and within twice the error of torch's own eager attention."""
    q, k, v = _qkv(grid.n_tokens, 8, 48, dtype, 2)
    go = torch.randn_like(q)
    got = _fwd_bwd(q, k, v, grid, go, "cuda")
    ref = _reference_fwd_bwd(q, k, v, grid, go)
    eager = _eager_lowp(q, k, v, grid, go)
    assert got[0].dtype == dtype and got[2].dtype == dtype
    for name, g, e, r in zip(
        ("out", "dq", "dk", "dv"), (got[0], *got[2:]), eager, (ref[0], *ref[2:]), strict=True
    ):
        err, base = rel_err(g, r), rel_err(e, r)
        assert err <= 2e-2 and err <= 2 * base, f"{name}: {err:.2e} vs eager {base:.2e}"


@pytest.mark.parametrize("dtype", LOW)
def test_attention_low_precision_within_twice_torch_eager(rig_grid, dtype):
    _assert_public_within_twice_eager(rig_grid, dtype)


@pytest.mark.parametrize(
    ("dim", "heads"),
    [(1, 3), (5, 2), (8, 1), (9, 3), (16, 5), (24, 2), (32, 2), (33, 1), (48, 3), (64, 2),
     (96, 1), (100, 1), (128, 2), (129, 1), (200, 1), (256, 2)],
)
def test_attention_every_lane_group_matches_reference(dim, heads):
    """The warp-level kernels' lane groups (L = 1 .. 32 lanes per (token, head) with E
    channels each, the narrow or the wide E as csrc/cuda/layout.h wide_lanes picks from C:
    both occur among these dims, forward and backward; odd head counts put several tokens in
    one warp) in float64 and float32 on dense cells (more candidates per window range than
    lanes in a group), wrap-around and clipped rows, and a grid narrower than the window
    (n_theta <= 2r: each cell once)."""
    grids = (_dense_grid(900, 7, 3, 5, n_images=3, seed=dim),
             _dense_grid(400, 3, 2, 5, n_images=2, seed=dim + 1))
    for grid, (dtype, tol) in itertools.product(
        grids, ((torch.float64, 1e-12), (torch.float32, 1e-5))
    ):
        q, k, v = _qkv(grid.n_tokens, heads, dim, dtype, dim)
        go = torch.randn_like(q)
        got = _fwd_bwd(q, k, v, grid, go, "cuda")
        ref = _reference_fwd_bwd(q, k, v, grid, go)
        for name, g, r in zip(
            ("out", "dq", "dk", "dv"), (got[0], *got[2:]), (ref[0], *ref[2:]), strict=True
        ):
            assert rel_err(g, r) <= tol, f"{name} {dtype}"
        finite = torch.isfinite(ref[1])
        assert torch.equal(torch.isfinite(got[1]).cpu(), finite) and finite.any()
        assert rel_err(got[1].cpu()[finite], ref[1][finite]) <= tol


def test_attention_non_contiguous_inputs():
    points, image_id, frame_id = _rig_tokens("paper", 1)
    grid = cdo.build_grid(points.cuda(), image_id.cuda(), backend="cuda")
    base = torch.randn(grid.n_tokens, 48, 8, device=DEV)
    q = base.transpose(1, 2)  # (T, 8, 48), non-contiguous
    k, v = torch.randn_like(q), torch.randn_like(q)
    got = cdo.windowed_attention(q, k, v, grid, backend="cuda")
    want = cdo.windowed_attention(q.contiguous(), k, v, grid, backend="cuda")
    assert got.is_contiguous() and torch.equal(got, want)


def test_head_dim_beyond_the_kernels_is_a_clear_error():
    points, image_id, _ = _rig_tokens("paper", 1)
    grid = cdo.build_grid(points.cuda(), image_id.cuda(), backend="cuda")
    q = torch.randn(grid.n_tokens, 2, 264, device=DEV)
    with pytest.raises(ValueError, match=r"q: the 'cuda' backend supports head dims C <= 256"):
        cdo.windowed_attention(q, q, q, grid, backend="cuda")


def test_raw_ops_reject_inputs_on_another_device():
    points, image_id, _ = _rig_tokens("paper", 1)
    grid = cdo.build_grid(points.cuda(), image_id.cuda(), backend="cuda")
    q = torch.randn(grid.n_tokens, 2, 16, device=DEV)
    args = (grid.cell, grid.image_id, grid.order, grid.offsets, grid.n_theta, grid.n_h, 5, True)
    with pytest.raises(RuntimeError, match="k and v must be on q's device"):
        torch.ops.crossdepth_ops.cuda_windowed_attention_fwd(q, q.cpu(), q, *args, 0.25)
    cpu_order = (grid.cell, grid.image_id, grid.order.cpu(), *args[3:])
    with pytest.raises(RuntimeError, match="order must be (a CUDA tensor|on)"):
        torch.ops.crossdepth_ops.cuda_windowed_attention_fwd(q, q, q, *cpu_order, 0.25)


def test_gradcheck_float64_on_gpu():
    g = torch.Generator().manual_seed(0)
    n = 80
    pts = (torch.randn(n, 3, generator=g, dtype=torch.float64) * 4).cuda()
    img = torch.randint(0, 3, (n,), generator=g).cuda()
    grid = cdo.build_grid(pts, img, n_theta=6, n_h=3, window=3, backend="cuda")
    assert cdo.window_neighbors(grid, backend="cuda")[1].numel() > 0
    q, k, v = _qkv(n, 2, 5, torch.float64, 3, grad=True)
    assert torch.autograd.gradcheck(
        lambda q, k, v: cdo.windowed_attention(q, k, v, grid, backend="cuda"), (q, k, v)
    )


def test_opcheck_on_cuda_tensors():
    points, image_id, frame_id = _rig_tokens("paper", 1)
    points, image_id, frame_id = points.cuda(), image_id.cuda(), frame_id.cuda()
    valid = torch.ones(points.shape[0], dtype=torch.bool, device=DEV)
    torch.library.opcheck(
        custom_ops.cylinder_bin_op, (points, frame_id, valid, None, 1, 360, 128, "cuda")
    )
    cell, _ = custom_ops.cylinder_bin_op(points, frame_id, valid, None, 1, 360, 128, "cuda")
    torch.library.opcheck(custom_ops.bucket_sort_op, (cell, 360 * 128, "cuda"))
    order, offsets, _ = custom_ops.bucket_sort_op(cell, 360 * 128, "cuda")
    q, k, v = _qkv(points.shape[0], 2, 16, torch.float32, 4)
    geo = (cell, image_id, order, offsets, 360, 128, 5, True, 0.25)
    torch.library.opcheck(custom_ops.windowed_attention_fwd_op, (q, k, v, *geo, "cuda"))
    out, lse = custom_ops.windowed_attention_fwd_op(q, k, v, *geo, "cuda")
    torch.library.opcheck(
        custom_ops.windowed_attention_bwd_op, (torch.randn_like(q), q, k, v, out, lse, *geo, "cuda")
    )


# ---------------------------------------------------------------------------------------
# determinism, host synchronisation, graphs, compile
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_bit_identical_run_to_run(rig_grid, dtype):
    q, k, v = _qkv(rig_grid.n_tokens, 8, 48, dtype, 5)
    go = torch.randn_like(q)
    first = _fwd_bwd(q, k, v, rig_grid, go, "cuda")
    for _ in range(2):
        again = _fwd_bwd(q, k, v, rig_grid, go, "cuda")
        for a, b in zip(first, again, strict=True):
            assert torch.equal(a, b)


def _pipeline(points, image_id, frame_id, q, k, v, go, n_frames):
    """bin -> sort -> attention fwd -> bwd through the kernel functions; no host read."""
    valid = torch.ones(points.shape[0], dtype=torch.bool, device=points.device)
    cell, _ = cuda_backend.cylinder_bin(points, frame_id, valid, None, n_frames, 360, 128)
    order, offsets, _ = cuda_backend.bucket_sort(cell, n_frames * 360 * 128)
    geo = (cell, image_id, order, offsets, 360, 128, 5, True, 48**-0.5)
    out, lse = cuda_backend.windowed_attention_fwd(q, k, v, *geo)
    dq, dk, dv = cuda_backend.windowed_attention_bwd(go, q, k, v, out, lse, *geo)
    return out, lse, dq, dk, dv


def _pipeline_inputs(seed: int, n_frames: int = 1):
    points, image_id, frame_id = (x.cuda() for x in _rig_tokens("paper", n_frames))
    points = points + 0.05 * seed  # new inputs, new cells
    q, k, v = _qkv(points.shape[0], 8, 48, torch.bfloat16, seed)
    return points, image_id, frame_id, q, k, v, torch.randn_like(q)


def test_no_host_sync_kernels():
    inputs = _pipeline_inputs(1, n_frames=2)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        _pipeline(*inputs, 2)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()


def test_no_host_sync_public_pipeline():
    points, image_id, frame_id, q, k, v, go = _pipeline_inputs(2, n_frames=2)
    q.requires_grad_(True)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        grid = cdo.build_grid(points, image_id, frame_id=frame_id, n_frames=2, backend="cuda")
        out = cdo.windowed_attention(q, k, v, grid, backend="cuda")
        out.backward(go)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()


def test_cuda_graph_capture_and_replay_with_new_inputs():
    static = [x.clone() for x in _pipeline_inputs(1)]
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        _pipeline(*static, 1)  # warm up outside the capture
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = _pipeline(*static, 1)
    for seed in (2, 3):
        fresh = _pipeline_inputs(seed)
        for dst, src in zip(static, fresh, strict=True):
            dst.copy_(src)
        graph.replay()
        want = _pipeline(*fresh, 1)
        for a, b in zip(captured, want, strict=True):
            assert torch.equal(a, b)


def test_torch_compile_fullgraph():
    class CrossAttention(torch.nn.Module):
        def forward(self, points, image_id, q, k, v):
            grid = cdo.build_grid(points, image_id, n_frames=1, backend="cuda")
            return cdo.windowed_attention(q, k, v, grid, backend="cuda")

    points, image_id, _, q, k, v, go = _pipeline_inputs(4)
    module = CrossAttention()
    compiled = torch.compile(module, fullgraph=True)
    q.requires_grad_(True)
    got = compiled(points, image_id, q, k, v)
    (dq,) = torch.autograd.grad(got, q, go)
    want = module(points, image_id, q, k, v)
    (dq_want,) = torch.autograd.grad(want, q, go)
    assert torch.equal(got, want) and torch.equal(dq, dq_want)


# ---------------------------------------------------------------------------------------
# worst cases
# ---------------------------------------------------------------------------------------
def test_all_tokens_in_one_cell():
    n = 2048
    cell = torch.full((n,), 7, dtype=torch.int64)
    image_id = torch.arange(n) % 3
    grid = CylinderGrid(
        cell=cell,
        image_id=image_id,
        frame_id=torch.zeros(n, dtype=torch.int64),
        order=torch.arange(n),
        offsets=torch.tensor([0] * 8 + [n] * 65),
        max_occupancy=torch.tensor(n),
        h_range=torch.zeros(1, 2),
        n_theta=8,
        n_h=9,
        window=3,
        n_frames=1,
        exclude_same_image=True,
    )
    gpu = _grid_to(grid, DEV)
    order, offsets, kmax = cdo.bucket_sort(gpu.cell, 72, return_max_occupancy=True, backend="cuda")
    assert torch.equal(order.cpu(), grid.order) and torch.equal(offsets.cpu(), grid.offsets)
    assert int(kmax) == n
    q, k, v = _qkv(n, 2, 16, torch.float32, 6)
    go = torch.randn_like(q)
    got = _fwd_bwd(q, k, v, gpu, go, "cuda")
    ref = _reference_fwd_bwd(q, k, v, gpu, go)
    for g, r in zip((got[0], *got[2:]), (ref[0], *ref[2:]), strict=True):
        assert rel_err(g, r) <= 1e-5


def test_bin_and_sort_beyond_2_pow_24_tokens():
    n = (1 << 24) + 1001
    g = torch.Generator(device="cuda").manual_seed(7)
    points = torch.randn(n, 3, generator=g, device=DEV) * 20
    frame_id = torch.randint(0, 2, (n,), generator=g, device=DEV)
    valid = torch.rand(n, generator=g, device=DEV) > 0.05
    cell, h_range = cdo.cylinder_bin(
        points, frame_id=frame_id, valid=valid, n_frames=2, backend="cuda"
    )
    ref_cell, ref_h = cdo.cylinder_bin(
        points, frame_id=frame_id, valid=valid, n_frames=2, backend="torch"
    )
    assert torch.equal(h_range, ref_h)
    diff = cell != ref_cell
    _assert_cells_match(cell[diff], ref_cell[diff], points[diff], 360)
    n_cells = 2 * 128 * 360
    got = cdo.bucket_sort(ref_cell, n_cells, return_max_occupancy=True, backend="cuda")
    ref = cdo.bucket_sort(ref_cell, n_cells, return_max_occupancy=True, backend="torch")
    for a, b in zip(got, ref, strict=True):
        assert torch.equal(a, b)


# ---------------------------------------------------------------------------------------
# dense references (also test_cuda_tiled.py's)
# ---------------------------------------------------------------------------------------
def _dense_mask(grid: CylinderGrid) -> Tensor:
    """(T, T) bool candidate mask from the reference's neighbour lists (CPU)."""
    cpu = _grid_to(grid, "cpu")
    nbr_off, nbr_idx = cdo.window_neighbors(cpu, backend="torch")
    n = cpu.n_tokens
    rows = torch.repeat_interleave(torch.arange(n), nbr_off[1:] - nbr_off[:-1])
    mask = torch.zeros(n, n, dtype=torch.bool)
    mask[rows, nbr_idx] = True
    return mask


def _dense_fwd(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Masked attention in q's dtype (torch's own low-precision arithmetic) -> (out, lse).

    One head at a time: at 2x (T = 23,040) all eight float64 (T, T) score matrices at once
    would need 34 GB, more than an 80 GB H100 holds next to the rest of the test session.
    """
    scale = q.shape[-1] ** -0.5
    not_mask = ~mask.to(q.device)
    outs, lses = [], []
    for h in range(q.shape[1]):
        s = (q[:, h] @ k[:, h].T) * scale
        s = s.masked_fill(not_mask, -math.inf)
        lses.append(torch.logsumexp(s.float(), dim=-1))
        p = torch.softmax(s, dim=-1).nan_to_num(0.0)
        outs.append(p @ v[:, h])
        del s, p
    return torch.stack(outs, 1), torch.stack(lses, 1)


def _dense_grid(
    n: int, n_theta: int, n_h: int, window: int, n_images: int, seed: int, invalid: float = 0.05,
    n_frames: int = 1,
) -> CylinderGrid:
    """A grid of random cells with many tokens per cell (multi-tile queries, multi-chunk keys)."""
    g = torch.Generator().manual_seed(seed)
    cell = torch.randint(0, n_frames * n_theta * n_h, (n,), generator=g)
    cell[torch.rand(n, generator=g) < invalid] = -1
    image_id = torch.randint(0, n_images, (n,), generator=g)
    return grid_from_cells(cell, image_id, n_theta=n_theta, n_h=n_h, window=window,
                           n_frames=n_frames, device=DEV)
