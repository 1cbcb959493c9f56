"""The tiled tensor-core kernels of the C++/CUDA backend (csrc/cuda/windowed_attention_
{fwd,bwd}_tiled.cu) on the GPU.

Through the raw ops ``cuda_windowed_attention_{fwd,bwd}_tiled``: against dense masked
attention in float64 and within twice torch's own low-precision error (docs/spec.md section 4),
on dense cells, large windows and the rigs; every launch layout they can take (cells per strip,
heads and warps per block, plain or pipelined staging: the ops' optional ``strip``, ``heads``,
``warps`` and ``pipelined`` arguments) gives the layout-independent bits it should; and the auto
choice of ``cuda_windowed_attention_{fwd,bwd}`` (their ``kernel="auto"``) takes the tiled kernel
from 32 expected keys a window. Skips and failures as test_cuda_backend.py's; the tiled kernels
also need compute capability 8.0.
"""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch
from torch import Tensor

from crossdepth_ops.backends import cuda as cuda_backend
from crossdepth_ops.grid import CylinderGrid

from .helpers import grid_args, rel_err
from .test_cuda_backend import (
    CUDA_MARKS,
    DEV,
    LOW,
    RIG_IDS,
    RIGS,
    _dense_fwd,
    _dense_grid,
    _dense_mask,
    _eager_lowp,
    _qkv,
    _reference_fwd_bwd,
    build_rig_grid,
    require_extension,
)

pytestmark = CUDA_MARKS

_OUTPUTS = ("out", "lse", "dq", "dk", "dv")


@pytest.fixture(autouse=True, scope="module")
def _tiled_kernels_run() -> None:
    """The extension loaded (else a failure) and a device the tiled kernels run on."""
    require_extension()
    if torch.cuda.get_device_capability(DEV) < (8, 0):
        pytest.skip("the tiled kernels need compute capability >= 8.0")


@pytest.fixture(scope="module", params=RIGS, ids=RIG_IDS)
def rig_grid(request) -> CylinderGrid:
    return build_rig_grid(*request.param)


def _fwd(q, k, v, grid, scale, **layout):
    return torch.ops.crossdepth_ops.cuda_windowed_attention_fwd_tiled(
        q, k, v, *grid_args(grid), scale, **layout
    )


def _bwd(go, q, k, v, out, lse, grid, scale, **layout):
    return torch.ops.crossdepth_ops.cuda_windowed_attention_bwd_tiled(
        go, q, k, v, out, lse, *grid_args(grid), scale, **layout
    )


def _tiled_fwd_bwd(q, k, v, go, grid, scale, fwd_layout=None, bwd_layout=None):
    """(out, lse, dq, dk, dv) from the raw tiled forward and backward ops, each with its layout
    overrides (dicts of the ops' optional arguments)."""
    out, lse = _fwd(q, k, v, grid, scale, **(fwd_layout or {}))
    return (out, lse, *_bwd(go, q, k, v, out, lse, grid, scale, **(bwd_layout or {})))


def _assert_bit_equal(got, want, what: str, names=_OUTPUTS) -> None:
    """Each output bit for bit; the message names the output and `what`."""
    for name, a, b in zip(names, got, want, strict=True):
        assert torch.equal(a, b), f"{name}: {what}"


def _check_tiled(grid: CylinderGrid, heads: int, dim: int, dtype: torch.dtype, seed: int,
                 **layout) -> None:
    """The tiled forward (with `layout`) against dense masked attention: out within 2e-2 of
    float64 and within twice torch's own `dtype` error, lse within 1e-3, zero rows where a query
    has no candidate, bit-identical on a second call."""
    q, k, v = _qkv(grid.n_tokens, heads, dim, dtype, seed)
    scale = dim**-0.5
    out, lse = _fwd(q, k, v, grid, scale, **layout)
    assert out.dtype == dtype and lse.dtype == torch.float32
    mask = _dense_mask(grid)
    ref_out, ref_lse = _dense_fwd(q.double(), k.double(), v.double(), mask)
    low_out, _ = _dense_fwd(q, k, v, mask)
    finite = torch.isfinite(ref_lse)
    assert torch.equal(torch.isfinite(lse), finite), "lse finiteness differs"
    assert torch.equal(out[~finite.any(1)].float(), torch.zeros_like(out[~finite.any(1)].float()))
    err, base = rel_err(out, ref_out), rel_err(low_out, ref_out)
    assert err <= 2e-2 and err <= 2 * base, f"out: {err:.2e} vs torch {dtype} {base:.2e}"
    assert rel_err(lse[finite], ref_lse[finite]) <= 1e-3
    again = _fwd(q, k, v, grid, scale, **layout)
    assert torch.equal(again[0], out) and torch.equal(again[1], lse), "not bit-identical"


def _dense_lowp_grads(q, k, v, mask, go):
    """dq, dk, dv of masked attention in q's dtype (torch's own low-precision autograd)."""
    q, k, v = (x.detach().requires_grad_(True) for x in (q, k, v))
    out, _ = _dense_fwd(q, k, v, mask)
    return torch.autograd.grad(out, (q, k, v), go)


def _check_tiled_bwd(grid: CylinderGrid, heads: int, dim: int, dtype, seed: int,
                     lowp_baseline, **layout) -> None:
    """The tiled backward (with `layout`) within 2e-2 of the float64 reference and within twice
    the error of `lowp_baseline(q, k, v, go)` -> (dq, dk, dv); bit-identical on a second call."""
    q, k, v = _qkv(grid.n_tokens, heads, dim, dtype, seed)
    go = torch.randn_like(q)
    scale = dim**-0.5
    out, lse = cuda_backend.windowed_attention_fwd(q, k, v, *grid_args(grid), scale)
    got = _bwd(go, q, k, v, out, lse, grid, scale, **layout)
    ref = _reference_fwd_bwd(q, k, v, grid, go)[2:]
    base = lowp_baseline(q, k, v, go)
    for name, g_, r, b in zip(("dq", "dk", "dv"), got, ref, base, strict=True):
        assert g_.dtype == dtype
        err, berr = rel_err(g_, r), rel_err(b, r)
        assert err <= 2e-2 and err <= 2 * berr, f"{name}: {err:.2e} vs torch {dtype} {berr:.2e}"
    again = _bwd(go, q, k, v, out, lse, grid, scale, **layout)
    assert all(torch.equal(a, b) for a, b in zip(again, got, strict=True)), "not bit-identical"


def _dense_baseline(grid: CylinderGrid):
    mask = _dense_mask(grid)
    return lambda q, k, v, go: _dense_lowp_grads(q, k, v, mask, go)


# ---------------------------------------------------------------------------------------
# the tiled forward
# ---------------------------------------------------------------------------------------
# The rigs but 4x, whose dense (T, T) masks are too large (an indirect parametrization).
@pytest.mark.parametrize(
    "rig_grid", [r for r in RIGS if r[0] != "4x"], indirect=True,
    ids=[i for r, i in zip(RIGS, RIG_IDS, strict=True) if r[0] != "4x"],
)
@pytest.mark.parametrize("dtype", LOW)
def test_tiled_forward_matches_dense_reference_on_rigs(rig_grid, dtype):
    _check_tiled(rig_grid, 8, 48, dtype, 11)


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "window", "dim", "heads"),
    [
        (3000, 16, 4, 5, 48, 2),
        (1500, 3, 2, 5, 16, 3),
        (2000, 9, 1, 3, 64, 1),
        (700, 1, 1, 1, 128, 2),
        (1200, 40, 6, 7, 32, 2),
        (900, 12, 3, 5, 96, 1),
    ],
)
def test_tiled_forward_dense_cells(n, n_theta, n_h, window, dim, heads):
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + dim)
    for dtype in LOW:
        _check_tiled(grid, heads, dim, dtype, n)
    no_excl = dataclasses.replace(grid, exclude_same_image=False)
    _check_tiled(no_excl, heads, dim, torch.bfloat16, n + 1)


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "dim", "heads"),
    [(3000, 16, 4, 48, 8), (2500, 12, 3, 48, 3), (400, 10, 4, 48, 5), (1500, 9, 2, 128, 3)],
)
def test_tiled_forward_heads_per_block(n, n_theta, n_h, dim, heads):
    """Every heads-per-block layout (heads=1|2|4, partial head groups included) gives
    bit-identical out and lse, and the automatic choice matches the reference."""
    grid = _dense_grid(n, n_theta, n_h, 5, n_images=3, seed=n + heads)
    q, k, v = _qkv(grid.n_tokens, heads, dim, torch.bfloat16, n)
    results = {g: _fwd(q, k, v, grid, dim**-0.5, heads=g) for g in (1, 2, 4)}
    for g in (2, 4):
        _assert_bit_equal(results[g], results[1], f"{g} heads per block differ from 1",
                          _OUTPUTS[:2])
    _check_tiled(grid, heads, dim, torch.bfloat16, n)


def _assert_tiled_like_warp(names, tiled, warp, ref) -> None:
    """Each tiled result within 2e-2 of the reference and within twice the warp kernel's error
    (+1e-3)."""
    for name, t, w, r in zip(names, tiled, warp, ref, strict=True):
        et, ew = rel_err(t, r), rel_err(w, r)
        assert et <= 2e-2 and et <= 2 * ew + 1e-3, f"{name}: tiled {et:.2e} vs warp {ew:.2e}"


def _kernel_fwd_bwd(q, k, v, go, grid, fwd_kernel: str, bwd_kernel: str):
    """(out, lse, dq, dk, dv) of cuda_windowed_attention_{fwd,bwd} with their `kernel`."""
    geo = (*grid_args(grid), q.shape[-1] ** -0.5)
    out, lse = cuda_backend.windowed_attention_fwd(q, k, v, *geo, kernel=fwd_kernel)
    grads = cuda_backend.windowed_attention_bwd(go, q, k, v, out, lse, *geo, kernel=bwd_kernel)
    return (out, lse, *grads)


def test_tiled_forward_chosen_explicitly_matches_the_warp_kernel():
    """kernel="tiled" against kernel="warp" in the forward (the warp backward after both):
    out, dq, dk, dv within the low-precision tolerance of each other's reference error."""
    grid = _dense_grid(2500, 24, 4, 5, n_images=4, seed=5)
    q, k, v = _qkv(grid.n_tokens, 4, 48, torch.bfloat16, 9)
    go = torch.randn_like(q)
    warp = _kernel_fwd_bwd(q, k, v, go, grid, "warp", "warp")
    tiled = _kernel_fwd_bwd(q, k, v, go, grid, "tiled", "warp")
    ref = _reference_fwd_bwd(q, k, v, grid, go)
    _assert_tiled_like_warp(("out", "dq", "dk", "dv"), (tiled[0], *tiled[2:]),
                            (warp[0], *warp[2:]), (ref[0], *ref[2:]))


def test_explicit_kernel_choice_errors():
    """kernel="tiled" where the tiled kernel does not support the inputs (float32) and an
    unknown kernel name are errors naming the argument."""
    grid = _dense_grid(200, 8, 2, 3, n_images=2, seed=1)
    q, k, v = _qkv(grid.n_tokens, 2, 16, torch.float32, 1)
    geo = (*grid_args(grid), 0.25)
    with pytest.raises(RuntimeError, match="windowed_attention_fwd: needs float16/bfloat16"):
        cuda_backend.windowed_attention_fwd(q, k, v, *geo, kernel="tiled")
    with pytest.raises(RuntimeError, match='kernel must be "auto", "warp" or "tiled"'):
        cuda_backend.windowed_attention_fwd(q, k, v, *geo, kernel="fast")
    out, lse = cuda_backend.windowed_attention_fwd(q, k, v, *geo)
    with pytest.raises(RuntimeError, match="windowed_attention_bwd: needs float16/bfloat16"):
        cuda_backend.windowed_attention_bwd(q, q, k, v, out, lse, *geo, kernel="tiled")


def test_invalid_layout_overrides_are_errors():
    grid = _dense_grid(300, 8, 2, 3, n_images=2, seed=2)
    q, k, v = _qkv(grid.n_tokens, 2, 16, torch.bfloat16, 2)
    with pytest.raises(RuntimeError, match="heads must be 1, 2 or 4"):
        _fwd(q, k, v, grid, 0.25, heads=3)
    out, lse = _fwd(q, k, v, grid, 0.25)
    with pytest.raises(RuntimeError, match="warps must be 4"):
        _bwd(q, q, k, v, out, lse, grid, 0.25, warps=8)


# ---------------------------------------------------------------------------------------
# the tiled backward
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "window", "dim", "heads"),
    [
        (2500, 16, 4, 5, 48, 2),
        (1200, 3, 2, 5, 16, 3),
        (1500, 9, 1, 3, 64, 1),
        (600, 1, 1, 1, 32, 2),
    ],
)
def test_tiled_backward_dense_cells(n, n_theta, n_h, window, dim, heads):
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + 7 * dim)
    baseline = _dense_baseline(grid)
    for dtype in LOW:
        _check_tiled_bwd(grid, heads, dim, dtype, n, baseline)


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "dim", "heads"),
    [(2500, 16, 4, 48, 8), (400, 10, 4, 48, 5), (1200, 12, 3, 64, 3), (300, 6, 2, 16, 2)],
)
def test_tiled_backward_heads_per_block(n, n_theta, n_h, dim, heads):
    """Every heads-per-block layout of both backward passes (heads=1|2|4, partial head groups
    included) gives bit-identical dq, dk, dv, and the automatic choice matches the reference."""
    grid = _dense_grid(n, n_theta, n_h, 5, n_images=3, seed=n + 3 * heads)
    q, k, v = _qkv(grid.n_tokens, heads, dim, torch.bfloat16, n + 1)
    go = torch.randn_like(q)
    scale = dim**-0.5
    out, lse = cuda_backend.windowed_attention_fwd(q, k, v, *grid_args(grid), scale)
    results = {g: _bwd(go, q, k, v, out, lse, grid, scale, heads=g) for g in (1, 2, 4)}
    for g in (2, 4):
        _assert_bit_equal(results[g], results[1], f"{g} heads per block differ from 1",
                          _OUTPUTS[2:])
    _check_tiled_bwd(grid, heads, dim, torch.bfloat16, n + 1, _dense_baseline(grid))


@pytest.mark.parametrize("dtype", LOW)
def test_tiled_backward_matches_reference_on_rigs(rig_grid, dtype):
    _check_tiled_bwd(rig_grid, 8, 48, dtype, 13,
                     lambda q, k, v, go: _eager_lowp(q, k, v, rig_grid, go)[1:])


def test_tiled_backward_chosen_explicitly_matches_the_warp_kernel():
    grid = _dense_grid(2000, 20, 4, 5, n_images=4, seed=21)
    q, k, v = _qkv(grid.n_tokens, 4, 32, torch.bfloat16, 23)
    go = torch.randn_like(q)
    warp = _kernel_fwd_bwd(q, k, v, go, grid, "warp", "warp")
    tiled = _kernel_fwd_bwd(q, k, v, go, grid, "warp", "tiled")
    ref = _reference_fwd_bwd(q, k, v, grid, go)
    assert torch.equal(tiled[0], warp[0])  # the same forward
    _assert_tiled_like_warp(("dq", "dk", "dv"), tiled[2:], warp[2:], ref[2:])


# ---------------------------------------------------------------------------------------
# the auto choice: tiled from 32 expected keys a window
# ---------------------------------------------------------------------------------------
def _auto_rule_grids() -> tuple[CylinderGrid, CylinderGrid]:
    """The auto rules' grids on either side of 32 expected keys per window: 50 (as the 4x rig:
    400 tokens * 25 / 200 cells) and the paper rig's (about 3)."""
    return _dense_grid(400, 40, 5, 5, n_images=4, seed=41), build_rig_grid("paper", 1)


def _assert_auto_picks(cases, make_run) -> None:
    """For each (grid, expected, other) of ``cases``, ``make_run(grid)`` (inputs drawn once)
    returns a call ``run(kernel)`` whose tensors with kernel="auto" are bit for bit those with
    ``expected``, and not all equal to those with ``other``."""
    for grid, expected, other in cases:
        run = make_run(grid)
        auto, forced, not_picked = run("auto"), run(expected), run(other)
        assert all(torch.equal(a, f) for a, f in zip(auto, forced, strict=True)), expected
        assert any(not torch.equal(a, n) for a, n in zip(auto, not_picked, strict=True)), (
            f"{other} gives the same bits: no evidence"
        )


def test_auto_backward_is_tiled_from_32_expected_keys():
    """The backward takes the tiled kernel from 32 expected keys per window on (625, and 50 as
    the 4x rig), and the warp kernel below (the paper rig, about 3): bit for bit the chosen
    kernel's gradients, and not the other kernel's."""
    large = _dense_grid(2000, 20, 4, 5, n_images=4, seed=31)  # 625 expected keys per window
    medium, small = _auto_rule_grids()

    def make_run(grid):
        q, k, v = _qkv(grid.n_tokens, 2, 32, torch.bfloat16, 37)
        go = torch.randn_like(q)
        return lambda kernel: _kernel_fwd_bwd(q, k, v, go, grid, "auto", kernel)[2:]

    cases = ((large, "tiled", "warp"), (medium, "tiled", "warp"), (small, "warp", "tiled"))
    _assert_auto_picks(cases, make_run)


def test_auto_forward_is_tiled_from_32_expected_keys():
    """The forward takes the tiled kernel from 32 expected keys per window on (a grid of 50, as
    the 4x rig) and the warp kernel below (the paper rig, about 3)."""
    medium, small = _auto_rule_grids()

    def make_run(grid):
        q, k, v = _qkv(grid.n_tokens, 2, 32, torch.bfloat16, 43)
        geo = (*grid_args(grid), 32**-0.5)
        return lambda kernel: cuda_backend.windowed_attention_fwd(q, k, v, *geo, kernel=kernel)

    cases = ((medium, "tiled", "warp"), (small, "warp", "tiled"))
    _assert_auto_picks(cases, make_run)


# ---------------------------------------------------------------------------------------
# strips of cells, warps per block, the pipelined staging (csrc/cuda/layout.h)
# ---------------------------------------------------------------------------------------
STRIP_GRIDS = [
    # n, n_theta, n_h, window, n_frames, dim, heads
    (1500, 40, 4, 5, 1, 48, 4),  # about 9 tokens per cell
    (700, 13, 3, 3, 2, 32, 2),  # rows of 13 cells (strips of 3 end with one of 1), 2 frames
    (900, 9, 2, 7, 1, 64, 3),  # S + 2r > n_theta beyond S = 3: clamped
    (400, 30, 5, 5, 1, 16, 1),  # under 3 tokens per cell: many empty strips and skipped chunks
]


@pytest.mark.parametrize(("n", "n_theta", "n_h", "window", "n_frames", "dim", "heads"),
                         STRIP_GRIDS)
def test_tiled_strips_match_reference(n, n_theta, n_h, window, n_frames, dim, heads):
    """The tiled forward and backward with every strip width (1, 2, 3, 4, 8, 16 cells,
    clamped where a strip's window would meet itself around the cylinder) match the
    reference, with and without the same-image exclusion, and are bit-identical run to run."""
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + dim, n_frames=n_frames)
    no_excl = dataclasses.replace(grid, exclude_same_image=False)
    for g_, strips in ((grid, (1, 2, 3, 4, 8, 16)), (no_excl, (1, 4))):
        baseline = _dense_baseline(g_)
        for strip in strips:
            _check_tiled(g_, heads, dim, torch.bfloat16, n, strip=strip)
            _check_tiled_bwd(g_, heads, dim, torch.bfloat16, n, baseline, strip=strip)


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "window"),
    [
        (1200, 64, 32, 31),  # 31 window rows: every lane of the reading warp but one has a row
        (600, 20, 40, 31),  # rows narrower than the window: each one range, wrapped or not
        (900, 48, 12, 21),  # rows clipped at the top and bottom of the grid
    ],
)
def test_tiled_large_windows_match_reference(n, n_theta, n_h, window):
    """Windows up to the tiled kernels' largest (31, up to 31 rows whose bounds one warp's
    lanes read at once and compact with a scan, tile_window.cuh window_bounds) match the
    reference, forward and backward, with strips of 1 and 8 cells and both stagings."""
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + window)
    baseline = _dense_baseline(grid)
    for layout in ({"strip": 1}, {"strip": 8, "pipelined": False},
                   {"strip": 8, "pipelined": True}):
        _check_tiled(grid, 2, 32, torch.bfloat16, n, **layout)
        _check_tiled_bwd(grid, 2, 32, torch.bfloat16, n, baseline, **layout)


def test_tiled_strips_heads_per_block_bit_identical():
    """With strips (S = 4), every heads-per-block layout gives bit-identical results."""
    grid = _dense_grid(1200, 24, 4, 5, n_images=3, seed=77)
    q, k, v = _qkv(grid.n_tokens, 5, 48, torch.bfloat16, 78)
    go = torch.randn_like(q)
    results = {
        g: _tiled_fwd_bwd(q, k, v, go, grid, 48**-0.5, {"strip": 4, "heads": g},
                          {"strip": 4, "heads": g})
        for g in (1, 2, 4)
    }
    for g in (2, 4):
        _assert_bit_equal(results[g], results[1], f"{g} heads per block differ from 1")


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "window", "dim", "heads", "layouts"),
    [
        # (S, G) forced; 30 tokens per cell: two tiles per cell, four rounds of 4 warps at G = 4
        (3600, 40, 3, 5, 48, 8, ((1, 1), (1, 2), (1, 4), (2, 2), (4, 1))),
        # 2 tokens per cell, the 4x occupancy: strips of 8 fill one or two tiles
        (960, 60, 8, 5, 48, 8, ((4, 4), (8, 4), (8, 2), (16, 4))),
        # C = 32 and 64, partial head groups, clamped strips, empty strips
        (1500, 13, 3, 3, 32, 3, ((1, 4), (3, 2), (8, 4))),
        (400, 30, 5, 5, 64, 5, ((1, 2), (8, 4))),
    ],
)
def test_tiled_forward_eight_warps_bit_identical(n, n_theta, n_h, window, dim, heads, layouts):
    """Eight warps per block change how many units a block of the forward runs per round, not
    the arithmetic: out and lse bit-identical to four warps for each forced strip width and
    heads per block, plain and pipelined."""
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + dim)
    q, k, v = _qkv(grid.n_tokens, heads, dim, torch.bfloat16, n)
    for (strip, g_), pipelined in itertools.product(layouts, (False, True)):
        layout = {"strip": strip, "heads": g_, "pipelined": pipelined}
        got = {w: _fwd(q, k, v, grid, dim**-0.5, warps=w, **layout) for w in (4, 8)}
        _assert_bit_equal(got[8], got[4], f"8 warps differ from 4 ({layout})", _OUTPUTS[:2])


@pytest.mark.parametrize("dtype", LOW)
def test_tiled_forward_eight_warps_match_reference_on_rigs(rig_grid, dtype):
    """The tiled forward with eight warps per block and its automatic layout otherwise
    (strips up to twice as full), then the tiled backward: within twice torch's own eager
    error on the rigs, 4x included."""
    q, k, v = _qkv(rig_grid.n_tokens, 8, 48, dtype, 2)
    go = torch.randn_like(q)
    got = _tiled_fwd_bwd(q, k, v, go, rig_grid, 48**-0.5, {"warps": 8})
    ref = _reference_fwd_bwd(q, k, v, rig_grid, go)
    eager = _eager_lowp(q, k, v, rig_grid, go)
    for name, g, e, r in zip(
        ("out", "dq", "dk", "dv"), (got[0], *got[2:]), eager, (ref[0], *ref[2:]), strict=True
    ):
        err, base = rel_err(g, r), rel_err(e, r)
        assert err <= 2e-2 and err <= 2 * base, f"{name}: {err:.2e} vs eager {base:.2e}"


@pytest.mark.parametrize("dim", [32, 48])
@pytest.mark.parametrize("n", [100, 200, 400, 1000])
def test_tiled_kernels_take_the_layout(layout_op, n, dim):
    """Without overrides, the tiled forward and the tiled backward each run the layout
    cuda_tiled_layout reports for them (strip width, heads and warps per block, staging; the
    two differ in W): bit for bit the results of forcing that layout. At C = 48 with 1000
    tokens the forward's strips are one cell, so it is pipelined with one head per block."""
    grid = _dense_grid(n, 100, 1, 5, n_images=3, seed=n, invalid=0.0)
    q, k, v = _qkv(grid.n_tokens, 2, dim, torch.bfloat16, n)
    go = torch.randn_like(q)
    scale = dim**-0.5

    def forced(backward: bool) -> dict:
        strip, heads, _, warps, pipe = layout_op(n, 2, dim, 100, 1, 5, 1, backward)
        return {"strip": strip, "heads": heads, "warps": warps, "pipelined": bool(pipe)}

    auto = _tiled_fwd_bwd(q, k, v, go, grid, scale)
    want = _tiled_fwd_bwd(q, k, v, go, grid, scale, forced(False), forced(True))
    _assert_bit_equal(auto, want, f"auto differs from forward {forced(False)}, "
                                  f"backward {forced(True)}")


@pytest.mark.parametrize(
    ("n", "n_theta", "n_h", "window", "dim", "heads", "dtype", "strip"),
    [
        # 30 tokens per cell: windows of 9 cells hold 4-5 chunks, two tiles per cell
        (3600, 40, 3, 5, 48, 8, torch.bfloat16, 1),
        # the 4x occupancy with strips of 8: windows of one or two chunks
        (960, 60, 8, 5, 48, 8, torch.bfloat16, 8),
        # float16, C = 16, 32, 64, 128, partial head groups, windows of 3, clamped strips
        (1500, 13, 3, 3, 32, 3, torch.float16, 1),
        (400, 30, 5, 5, 64, 5, torch.bfloat16, 4),
        (2000, 9, 1, 3, 16, 1, torch.float16, 1),
        (1200, 20, 4, 5, 128, 3, torch.bfloat16, 2),
    ],
)
def test_tiled_pipelined_bit_identical(n, n_theta, n_h, window, dim, heads, dtype, strip):
    """The pipelined kernels stage the same chunks in the same order (the next chunk's rows
    in flight through cp.async): out and lse, and dq, dk, dv of the tiled backward (C <= 64),
    bit-identical to the plain kernels, with their own heads per block and a forced G, and in
    the forward with four and eight warps per block."""
    grid = _dense_grid(n, n_theta, n_h, window, n_images=3, seed=n + dim)
    q, k, v = _qkv(grid.n_tokens, heads, dim, dtype, n)
    go = torch.randn_like(q)
    scale = dim**-0.5
    big_g = 4 if dim <= 64 else 2

    def run(pipelined: bool, **fwd_extra) -> tuple[Tensor, ...]:
        layout = {"strip": strip, "pipelined": pipelined}
        fwd_layout = {**layout, **fwd_extra}
        if dim > 64:
            return _fwd(q, k, v, grid, scale, **fwd_layout)
        bwd_layout = {**layout, **({"heads": fwd_extra["heads"]} if "heads" in fwd_extra
                                   else {})}
        return _tiled_fwd_bwd(q, k, v, go, grid, scale, fwd_layout, bwd_layout)

    want = run(False)
    for extra in ({"warps": 4}, {"warps": 8}, {"warps": 8, "heads": big_g}, {"heads": big_g}):
        _assert_bit_equal(run(True, **extra), want, f"pipelined differs ({extra}, S = {strip})",
                          _OUTPUTS if dim <= 64 else _OUTPUTS[:2])
