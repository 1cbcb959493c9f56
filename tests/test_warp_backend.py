"""The Warp backend against the torch reference: rigs, edge cases, autograd, errors, cache.

Kernel functions are compared one by one on the same inputs (docs/backends.md), so a
mismatch names the op: cells exactly except tokens within 1e-5 (relative) of a bin edge,
order/offsets/max occupancy/lists exactly, attention within the tolerances of docs/spec.md against
the float64 reference. Runs on the CPU (and on CUDA where Warp sees a GPU).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.backends import torch_ref
from crossdepth_ops.rigs import make_rig

from .helpers import assert_rel_close, random_rig_grid, random_small_problem
from .helpers import grid_args as grid_arguments

# warp-lang is an optional extra; without it the package's import raises ModuleNotFoundError
# (tests/test_packaging.py checks that the library works without it).
warp_backend = pytest.importorskip("crossdepth_ops.backends.warp", reason="no warp-lang")

CPU = torch.device("cpu")


def _devices() -> list:
    params = [pytest.param(CPU, id="cpu")]
    cuda_ok = torch.cuda.is_available() and warp_backend.availability(torch.device("cuda")) is None
    params.append(
        pytest.param(
            torch.device("cuda"),
            id="cuda",
            marks=pytest.mark.skipif(not cuda_ok, reason="no CUDA device that Warp sees"),
        )
    )
    return params


DEVICES = _devices()


# ----------------------------------------------------------------------------- comparisons


def _near_bin_edge(
    points: torch.Tensor, h_range: torch.Tensor, frame_id: torch.Tensor, n_theta: int, n_h: int
) -> torch.Tensor:
    """(T,) bool: the float64 continuous u or v lies within 1e-5 (relative) of an integer."""
    p = points.double().cpu()
    x, y, z = p.unbind(1)
    u = (torch.atan2(y, x) + math.pi) * (n_theta / (2 * math.pi))
    h_rng = h_range.double().cpu()[frame_id.cpu()]
    v = (z / torch.sqrt(x * x + y * y) - h_rng[:, 0]) / (h_rng[:, 1] - h_rng[:, 0]) * n_h

    def near(c: torch.Tensor) -> torch.Tensor:
        edge = torch.round(c)
        return (c - edge).abs() <= 1e-5 * edge.abs().clamp(min=1.0)

    return near(u) | near(v)


def check_binning(points, frame_id, valid, n_frames, n_theta, n_h, h_range=None) -> torch.Tensor:
    """Warp cylinder_bin equals the reference; returns the reference cells."""
    got_cell, got_range = warp_backend.cylinder_bin(
        points, frame_id, valid, h_range, n_frames, n_theta, n_h
    )
    ref_cell, ref_range = torch_ref.cylinder_bin(
        points, frame_id, valid, h_range, n_frames, n_theta, n_h
    )
    assert got_cell.dtype == torch.int64 and got_range.dtype == points.dtype
    assert torch.equal(got_range, ref_range)
    differ = got_cell != ref_cell
    if differ.any():
        both_valid = (got_cell >= 0) & (ref_cell >= 0)
        edge = _near_bin_edge(points, ref_range, frame_id, n_theta, n_h).to(differ.device)
        assert bool((both_valid & edge)[differ].all()), (
            f"cells differ off bin edges at {differ.nonzero()[:10]}"
        )
    return ref_cell


def check_sort(cell: torch.Tensor, n_cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    got = warp_backend.bucket_sort(cell, n_cells)
    ref = torch_ref.bucket_sort(cell, n_cells)
    for name, g, r in zip(("order", "offsets", "max_occupancy"), got, ref, strict=True):
        assert g.dtype == torch.int64 and g.shape == r.shape and g.device == cell.device, name
        assert torch.equal(g, r), name
    return ref[0], ref[1]


def check_attention(grid_args: tuple, n_heads: int, head_dim: int, seed: int = 0) -> None:
    """Forward and gradients of float32 and float64 Warp against the float64 reference."""
    cell = grid_args[0]
    g = torch.Generator().manual_seed(seed)
    q, k, v, d_out = (
        torch.randn(cell.shape[0], n_heads, head_dim, generator=g, dtype=torch.float64).to(
            cell.device
        )
        for _ in range(4)
    )
    scale = head_dim**-0.5
    ref_out, ref_lse = torch_ref.windowed_attention_fwd(q, k, v, *grid_args, scale)
    ref_grads = torch_ref.windowed_attention_bwd(
        d_out, q, k, v, ref_out, ref_lse, *grid_args, scale
    )
    for dtype, tol in ((torch.float32, 1e-5), (torch.float64, 1e-12)):
        qd, kd, vd, dod = (t.to(dtype) for t in (q, k, v, d_out))
        out, lse = warp_backend.windowed_attention_fwd(qd, kd, vd, *grid_args, scale)
        assert out.dtype == dtype and lse.dtype == dtype and lse.shape == (cell.shape[0], n_heads)
        assert_rel_close(out, ref_out, tol, "out")
        finite = torch.isfinite(ref_lse)
        assert torch.equal(torch.isfinite(lse), finite)
        assert_rel_close(lse[finite], ref_lse[finite], tol, "lse")
        grads = warp_backend.windowed_attention_bwd(dod, qd, kd, vd, out, lse, *grid_args, scale)
        for name, got, ref in zip(("dq", "dk", "dv"), grads, ref_grads, strict=True):
            assert got.dtype == dtype
            assert_rel_close(got, ref, tol, name)


def check_pipeline(
    points,
    image_id,
    frame_id,
    valid,
    *,
    n_frames,
    n_theta,
    n_h,
    window,
    exclude_same_image=True,
    n_heads=2,
    head_dim=5,
    h_range=None,
) -> None:
    """Every kernel function of the Warp backend against the reference, step by step."""
    cell = check_binning(points, frame_id, valid, n_frames, n_theta, n_h, h_range)
    order, offsets = check_sort(cell, n_frames * n_h * n_theta)
    grid_args = (cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image)
    got = warp_backend.window_neighbors(*grid_args)
    ref = torch_ref.window_neighbors(*grid_args)
    assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
    check_attention(grid_args, n_heads, head_dim)


# ----------------------------------------------------------------------------- rigs


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "config, n_frames", [("paper", 1), ("2x", 1), ("paper", 2)], ids=["paper", "2x", "paper-2f"]
)
def test_rigs_match_reference(device, config, n_frames):
    rig = make_rig(config, n_frames=n_frames, seed=3)
    points, image_id, frame_id = (t.to(device) for t in rig.packed())
    valid = torch.ones(points.shape[0], dtype=torch.bool, device=device)
    # H and C kept small: the reference's padded blocks cost H * C per pair on the CPU.
    check_pipeline(
        points,
        image_id,
        frame_id,
        valid,
        n_frames=n_frames,
        n_theta=360,
        n_h=128,
        window=5,
        n_heads=2,
        head_dim=8,
    )


@pytest.mark.parametrize("device", DEVICES)
def test_standard_head_shape(device):
    """H = 8, C = 48 (the standard configs) on a small rig-like grid."""
    grid = random_rig_grid(300, 4, 5, n_theta=12, n_h=4, n_frames=2)
    args = (
        grid.cell,
        grid.image_id,
        grid.order,
        grid.offsets,
        grid.n_theta,
        grid.n_h,
        grid.window,
        True,
    )
    check_attention(tuple(a.to(device) if isinstance(a, torch.Tensor) else a for a in args), 8, 48)


@pytest.mark.parametrize("head_dim", [16, 48])
def test_specialised_kernels_on_paper_rig(head_dim):
    """The CPU kernels specialised for C (SPECIALISED_HEAD_DIMS) on the paper rig, where the
    launches are split over two threads: against the reference, and bit-identical to the same
    kernels run on one thread."""
    attention_rows = sys.modules["crossdepth_ops.backends.warp.windowed_attention_rows"]
    assert head_dim in attention_rows.SPECIALISED_HEAD_DIMS
    points, image_id, frame_id = make_rig("paper", seed=5).packed()
    cell, _ = warp_backend.cylinder_bin(
        points, frame_id, torch.ones_like(image_id, dtype=torch.bool), None, 1, 360, 128
    )
    order, offsets, _ = warp_backend.bucket_sort(cell, 360 * 128)
    grid_args = (cell, image_id, order, offsets, 360, 128, 5, True)
    check_attention(grid_args, 2, head_dim, seed=1)

    g = torch.Generator().manual_seed(2)
    q, k, v, d_out = (torch.randn(cell.shape[0], 3, head_dim, generator=g) for _ in range(4))

    def run() -> list[torch.Tensor]:
        out, lse = warp_backend.windowed_attention_fwd(q, k, v, *grid_args, 0.3)
        grads = warp_backend.windowed_attention_bwd(d_out, q, k, v, out, lse, *grid_args, 0.3)
        return [out, lse, *grads]

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        split = run()
        torch.set_num_threads(1)
        serial = run()
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(split, serial, strict=True):
        assert torch.equal(a.view(torch.uint8), b.view(torch.uint8))


def test_launches_on_torch_openmp_threads_match_thread_pool(monkeypatch):
    """launch_parallel on torch's OpenMP team (where torch runs on libgomp) gives the bits of
    the thread-pool fallback, and a failing launch in the team raises on the caller."""
    runtime = sys.modules["crossdepth_ops.backends.warp._runtime"]
    openmp = runtime._openmp()
    if sys.platform == "linux" and "backend: OpenMP" in torch.__config__.parallel_info():
        assert openmp is not None
    if openmp is None:
        pytest.skip("torch does not run on GNU OpenMP here")
    points, image_id, frame_id = make_rig("paper", seed=6).packed()
    cell, _ = warp_backend.cylinder_bin(
        points, frame_id, torch.ones_like(image_id, dtype=torch.bool), None, 1, 360, 128
    )
    order, offsets, _ = warp_backend.bucket_sort(cell, 360 * 128)
    grid_args = (cell, image_id, order, offsets, 360, 128, 5, True)
    g = torch.Generator().manual_seed(3)
    q, k, v, d_out = (torch.randn(cell.shape[0], 2, 16, generator=g) for _ in range(4))

    def run() -> list[torch.Tensor]:
        out, lse = warp_backend.windowed_attention_fwd(q, k, v, *grid_args, 0.3)
        grads = warp_backend.windowed_attention_bwd(d_out, q, k, v, out, lse, *grid_args, 0.3)
        return [out, lse, *grads]

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        run()  # the first launch of each kernel runs its ranges serially
        team = run()
        monkeypatch.setattr(runtime, "_openmp", lambda: None)  # the thread-pool fallback
        pool = run()
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(team, pool, strict=True):
        assert torch.equal(a.view(torch.uint8), b.view(torch.uint8))
    with pytest.raises(RuntimeError, match="wp.kernel"):
        openmp.run([(None, 1, [], torch.device("cpu"))] * 2)


# ----------------------------------------------------------------------------- edge cases


def _ring(n: int, theta_offset: float = 0.0, z: float = 0.0) -> torch.Tensor:
    theta = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n) - math.pi + theta_offset
    return torch.stack([torch.cos(theta), torch.sin(theta), torch.full_like(theta, z)], dim=1)


def _edge_case(name: str) -> dict:
    """Points and grid parameters of one foundation edge case (float64 points)."""
    g = torch.Generator().manual_seed(sum(map(ord, name)))
    grid = {"n_theta": 8, "n_h": 4, "window": 3, "n_frames": 1}
    if name == "bin_edges_and_pi":
        # exactly on the u edges, theta = +pi and -pi (atan2 of +0 and -0), both wraps of u
        points = torch.cat(
            [
                _ring(8),
                _ring(8, z=0.5),
                _ring(8, 2 * math.pi / 8 - 1e-9, z=-0.5),
                torch.tensor([[-1.0, 0.0, 0.2], [-1.0, -0.0, 0.2], [1.0, 0.0, 0.1]]),
            ]
        )
    elif name == "rows_clipped":
        points = torch.cat([_ring(8, 0.1, z) for z in (-1.0, -0.9, 0.0, 0.9, 1.0)])
        grid.update(n_h=5, window=5)
    elif name == "n_theta_3_window_5":
        points = torch.randn(40, 3, generator=g, dtype=torch.float64)
        grid.update(n_theta=3, n_h=2, window=5)
    elif name == "n_h_1":
        points = torch.randn(40, 3, generator=g, dtype=torch.float64)
        grid.update(n_h=1, window=3)
    elif name == "degenerate_h_range":
        points = _ring(16, 0.05, z=0.3)
    elif name == "one_cell":
        points = (
            torch.tensor([[2.0, 1.0, 0.5]], dtype=torch.float64).repeat(12, 1)
            * torch.arange(1, 13)[:, None]
        )
    elif name == "empty_cells":
        points = torch.randn(30, 3, generator=g, dtype=torch.float64)
        grid.update(n_theta=360, n_h=128, window=5)
    elif name == "invalid_tokens":
        points = torch.randn(40, 3, generator=g, dtype=torch.float64)
        points[0, 0] = math.nan
        points[1, 2] = math.inf
        points[2, :2] = 0.0  # rho = 0
        points[3, :2] = 1e-7  # rho <= 1e-6
    elif name == "two_frames":
        points = torch.randn(60, 3, generator=g, dtype=torch.float64)
        grid.update(n_frames=3)  # frame 2 has no token: h range (0, 0)
    else:
        raise AssertionError(name)
    n = points.shape[0]
    valid = torch.ones(n, dtype=torch.bool)
    if name == "invalid_tokens":
        valid[4] = False
    frame_id = (
        torch.randint(0, 2, (n,), generator=g)
        if name == "two_frames"
        else torch.zeros(n, dtype=torch.int64)
    )
    image_id = torch.arange(n) % 3
    return {"points": points, "image_id": image_id, "frame_id": frame_id, "valid": valid, **grid}


EDGE_CASES = [
    "bin_edges_and_pi",
    "rows_clipped",
    "n_theta_3_window_5",
    "n_h_1",
    "degenerate_h_range",
    "one_cell",
    "empty_cells",
    "invalid_tokens",
    "two_frames",
]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", EDGE_CASES)
def test_edge_cases_match_reference(device, dtype, case):
    c = _edge_case(case)
    tensors = {key: c.pop(key).to(device) for key in ("points", "image_id", "frame_id", "valid")}
    tensors["points"] = tensors["points"].to(dtype)
    for exclude in (True, False):
        check_pipeline(**tensors, **c, exclude_same_image=exclude)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", range(24))
def test_random_small_grids_match_reference(device, seed):
    c = random_small_problem(seed)
    c = {key: val.to(device) if isinstance(val, torch.Tensor) else val for key, val in c.items()}
    check_pipeline(**c)


@pytest.mark.parametrize("device", DEVICES)
def test_wrap_cells_match_reference(device):
    """Cells given directly: window wrap at u = 0 and n_theta - 1, clipped rows, many per cell."""
    n_theta, n_h = 10, 3
    cells = [0, 9, 1, 8, 0, 9, 10, 19, 29, 20, 5, 5, 5, -1, 0, 9, 29, 20]
    cell = torch.tensor(cells, device=device)
    image_id = torch.arange(len(cells), device=device) % 4
    order, offsets = check_sort(cell, n_theta * n_h)
    for window in (1, 3, 5, 11):
        grid_args = (cell, image_id, order, offsets, n_theta, n_h, window, True)
        got, ref = warp_backend.window_neighbors(*grid_args), torch_ref.window_neighbors(*grid_args)
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
        check_attention(grid_args, 3, 4)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_input(device):
    empty = torch.empty(0, dtype=torch.int64, device=device)
    cell, h_range = warp_backend.cylinder_bin(
        torch.empty(0, 3, device=device), empty, empty.bool(), None, 2, 8, 4
    )
    assert cell.shape == (0,) and torch.equal(h_range, torch.zeros(2, 2, device=device))
    order, offsets, max_occupancy = warp_backend.bucket_sort(cell, 64)
    assert order.shape == (0,) and torch.equal(
        offsets, torch.zeros(65, dtype=torch.int64, device=device)
    )
    assert max_occupancy.shape == () and int(max_occupancy) == 0


# ----------------------------------------------------------------------------- public API


def _small_grid(seed: int = 4) -> cdo.CylinderGrid:
    return random_rig_grid(60, 3, seed, n_theta=6, n_h=3, window=3, backend="warp")


def test_gradcheck_float64_through_public_op():
    grid = _small_grid()
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(60, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
        for _ in range(3)
    )
    assert torch.autograd.gradcheck(
        lambda q, k, v: cdo.windowed_attention(q, k, v, grid, backend="warp"), (q, k, v)
    )


def test_opcheck_public_ops():
    grid = _small_grid()
    points = torch.randn(50, 3, dtype=torch.float64)
    ids = torch.zeros(50, dtype=torch.int64)
    ops = torch.ops.crossdepth_ops
    torch.library.opcheck(ops.cylinder_bin.default, (points, ids, ids >= 0, None, 1, 8, 4, "warp"))
    torch.library.opcheck(ops.bucket_sort.default, (grid.cell, grid.n_cells, "warp"))
    grid_args = grid_arguments(grid)
    g = torch.Generator().manual_seed(1)
    # no requires_grad: the operators' gradient is the autograd.Function around them,
    # checked through the public op by test_gradcheck_float64_through_public_op
    q, k, v, d_out = (torch.randn(60, 2, 3, generator=g, dtype=torch.float64) for _ in range(4))
    torch.library.opcheck(ops.windowed_attention_fwd.default, (q, k, v, *grid_args, 0.5, "warp"))
    out, lse = ops.windowed_attention_fwd(q, k, v, *grid_args, 0.5, "warp")
    torch.library.opcheck(
        ops.windowed_attention_bwd.default, (d_out, q, k, v, out, lse, *grid_args, 0.5, "warp")
    )
    torch.library.opcheck(
        ops.window_neighbors.default,
        (*grid_args, "warp"),
        test_utils=("test_schema", "test_faketensor"),
    )


def test_deterministic_on_paper_rig():
    points, image_id, frame_id = make_rig("paper", seed=1).packed()

    def run():
        grid = cdo.build_grid(points, image_id, frame_id=frame_id, n_frames=1, backend="warp")
        g = torch.Generator().manual_seed(2)
        q, k, v = (
            torch.randn(points.shape[0], 2, 8, generator=g, requires_grad=True) for _ in range(3)
        )
        out = cdo.windowed_attention(q, k, v, grid, backend="warp")
        out.backward(torch.ones_like(out))
        lists = cdo.window_neighbors(grid, backend="warp")
        return [
            grid.cell,
            grid.order,
            grid.offsets,
            grid.h_range,
            *lists,
            out,
            q.grad,
            k.grad,
            v.grad,
        ]

    first, second = run(), run()
    for a, b in zip(first, second, strict=True):
        # bit-identical, -0.0 vs 0.0 included
        assert torch.equal(a.detach().view(torch.uint8), b.detach().view(torch.uint8))


BAD_CALLS = {
    "points_shape": (
        lambda grid: cdo.build_grid(
            torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64), backend="warp"
        ),
        ValueError,
        r"^points: expected shape \(T, 3\)",
    ),
    "image_id_dtype": (
        lambda grid: cdo.build_grid(torch.zeros(5, 3), torch.zeros(5), backend="warp"),
        TypeError,
        r"^image_id: expected an integer dtype",
    ),
    "even_window": (
        lambda grid: cdo.build_grid(
            torch.ones(5, 3), torch.zeros(5, dtype=torch.int64), window=4, backend="warp"
        ),
        ValueError,
        r"^window: expected an odd int",
    ),
    "n_cells": (
        lambda grid: cdo.bucket_sort(torch.zeros(3, dtype=torch.int64), 0, backend="warp"),
        ValueError,
        r"^n_cells: expected an int >= 1",
    ),
    "q_shape": (
        lambda grid: cdo.windowed_attention(
            torch.zeros(60, 2), torch.zeros(60, 2), torch.zeros(60, 2), grid, backend="warp"
        ),
        ValueError,
        r"^q: expected shape \(T, H, C\)",
    ),
    "not_a_grid": (
        lambda grid: cdo.windowed_attention(*[torch.zeros(4, 1, 2)] * 3, object(), backend="warp"),
        TypeError,
        r"^grid: expected a CylinderGrid",
    ),
}


@pytest.mark.parametrize("call", list(BAD_CALLS))
def test_bad_input_is_rejected_before_any_warp_kernel(call, monkeypatch):
    """Bad input to a public op with backend="warp" raises the error naming the argument before
    the call reaches the Warp backend: its kernel functions are replaced by ones that fail."""
    grid = _small_grid()

    def reached(*args: object) -> None:
        raise AssertionError("bad input reached a Warp kernel function")

    for name in warp_backend.__all__:
        if name not in ("availability", "warm_cache"):
            monkeypatch.setattr(warp_backend, name, reached)
    function, error, message = BAD_CALLS[call]
    with pytest.raises(error, match=message):
        function(grid)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_attention_is_a_clear_type_error(dtype):
    grid = _small_grid()
    q = torch.zeros(60, 1, 4, dtype=dtype)
    with pytest.raises(TypeError, match=r"'warp' backend supports .*float32.*float64"):
        cdo.windowed_attention(q, q, q, grid, backend="warp")
    grid_args = grid_arguments(grid)
    with pytest.raises(TypeError, match="warp backend supports float32 and float64"):
        warp_backend.windowed_attention_fwd(q, q, q, *grid_args, 0.5)


# ----------------------------------------------------------------------------- import and cache


def test_import_is_lazy_and_cache_directory_is_honoured(tmp_path):
    """Import compiles nothing, imports no Warp; warm_cache fills CROSSDEPTH_OPS_WARP_CACHE."""
    script = textwrap.dedent(f"""
        import os, sys
        import crossdepth_ops, crossdepth_ops.backends.warp as w
        assert w.availability(__import__("torch").device("cpu")) is None
        assert "warp" not in sys.modules, "importing the backend imported warp"
        assert not os.listdir({str(tmp_path)!r}), "importing the backend wrote to the kernel cache"
        w.warm_cache("cpu")
        version = __import__("warp").config.version
        print(sorted(os.listdir(os.path.join({str(tmp_path)!r}, version))))
    """)
    env = {**os.environ, "CROSSDEPTH_OPS_WARP_CACHE": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    listing = result.stdout.strip().splitlines()[-1]
    for op in ("cylinder_bin", "bucket_sort", "window_neighbors", "windowed_attention"):
        assert f"wp_crossdepth_ops.backends.warp.{op}_" in listing, listing


def test_warp_is_quiet_unless_asked_for():
    """A process whose first import of Warp is crossdepth_ops' prints no Warp banner and no
    module-load line; Warp's own setting (warp.config.log_level) brings the lines back."""
    script = textwrap.dedent("""
        import torch
        import crossdepth_ops as cdo
        cdo.cylinder_bin(torch.randn(50, 3), backend="warp")
        import warp
        assert warp.config.log_level == warp.LOG_WARNING, warp.config.log_level
        print("--- asked for ---", flush=True)
        warp.config.log_level = warp.LOG_INFO
        cdo.bucket_sort(torch.zeros(50, dtype=torch.int64), 8, backend="warp")
    """)
    result = subprocess.run(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout
    quiet, _, asked = result.stdout.partition("--- asked for ---")
    assert asked, result.stdout
    assert "initialized" not in quiet and "Module " not in quiet, quiet
    assert "Module crossdepth_ops.backends.warp.bucket_sort" in asked, asked


def test_a_program_that_imported_warp_keeps_its_log_level():
    """crossdepth_ops changes no Warp setting of a program that imported Warp before it."""
    script = textwrap.dedent("""
        import warp
        import torch
        import crossdepth_ops as cdo
        cdo.cylinder_bin(torch.randn(50, 3), backend="warp")
        assert warp.config.log_level == warp.LOG_INFO, warp.config.log_level
    """)
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert "Module crossdepth_ops.backends.warp.cylinder_bin" in result.stdout, result.stdout
