"""The Triton backend against the pure-torch reference (the oracle).

On the GPU (skipped without a CUDA device of compute capability >= 8.0): the attention kernels
on the benchmark rigs and on edge grids (n_theta = 1, n_h = 1, windows 1 to 7, n_theta <= 2r,
several frames, exclusion off, all tokens invalid, T = 0, every head dim up to 256), float32
within 1e-5 of a float64 reference and float16/bfloat16 within twice PyTorch's own eager error
(and 2e-2), bit-identical run to run and for every tuned configuration, opcheck, no host
synchronisation, CUDA graph capture and torch.compile(fullgraph=True).

Without a GPU: the same kernels under Triton's CPU interpreter (a subprocess with
TRITON_INTERPRET=1, which must be set before triton is imported) on tiny grids, and the
host-side rules (layout, tuning API, availability, errors).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import Tensor

pytest.importorskip("triton")

import crossdepth_ops as cdo  # noqa: E402
from crossdepth_ops.backends import torch_ref  # noqa: E402
from crossdepth_ops.backends import triton as tb  # noqa: E402
from crossdepth_ops.backends.triton import ops as tops  # noqa: E402
from crossdepth_ops.backends.triton import tuning  # noqa: E402
from crossdepth_ops.rigs import make_rig  # noqa: E402

from .helpers import (  # noqa: E402
    eager_padded_attention,
    grid_args,
    grid_from_cells,
    random_rig_grid,
    rel_err,
)

REPO = Path(__file__).resolve().parents[1]
DEV = torch.device("cuda")
_REASON = tb.availability(DEV)
gpu = pytest.mark.skipif(_REASON is not None, reason=str(_REASON))
LOW = (torch.float16, torch.bfloat16)


@pytest.fixture(autouse=True)
def _untuned():
    """Tests run the default configs (tuning would compile and time every candidate per
    size); test_autotune_times_once_and_caches turns it on for itself."""
    tb.set_autotune(False)
    yield
    tb.set_autotune(True)


# ---------------------------------------------------------------------------------------
# helpers (shared by the GPU tests and the interpreter run)
# ---------------------------------------------------------------------------------------
def _qkv(n: int, h: int, c: int, dtype: torch.dtype, seed: int, device) -> list[Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(n, h, c, generator=g).to(device=device, dtype=dtype) for _ in range(4)]


def _on(ga: tuple, device) -> tuple:
    return tuple(x.to(device) if isinstance(x, Tensor) else x for x in ga)


def _triton_fwd_bwd(q, k, v, go, ga, scale):
    out, lse = tb.windowed_attention_fwd(q, k, v, *ga, scale)
    dq, dk, dv = tb.windowed_attention_bwd(go, q, k, v, out, lse, *ga, scale)
    return out, lse, dq, dk, dv


def _reference(q, k, v, go, ga, scale, device="cpu"):
    """Float64 results of the torch reference (on ``device``), moved to the CPU."""
    qd, kd, vd, god = (x.double().to(device) for x in (q, k, v, go))
    gd = _on(ga, device)
    out, lse = torch_ref.windowed_attention_fwd(qd, kd, vd, *gd, scale)
    grads = torch_ref.windowed_attention_bwd(god, qd, kd, vd, out, lse, *gd, scale)
    return tuple(x.cpu() for x in (out, lse, *grads))


def _assert_fp32_close(got, ref, tol: float = 1e-5) -> None:
    """docs/spec.md section 4 for float32: out, lse (finite entries), every gradient."""
    out, lse, *grads = (x.cpu() for x in got)
    assert out.dtype == torch.float32 and lse.dtype == torch.float32
    finite = torch.isfinite(ref[1])
    assert torch.equal(torch.isfinite(lse), finite), "empty sets differ (lse = -inf)"
    assert torch.equal(out[~finite.any(1)], torch.zeros_like(out[~finite.any(1)]))
    for name, g, r in zip(("out", "dq", "dk", "dv"), (out, *grads), (ref[0], *ref[2:])):
        assert rel_err(g, r) <= tol, f"{name}: {rel_err(g, r):.2e}"
    if finite.any():
        assert rel_err(lse[finite], ref[1][finite]) <= tol


def _edge_grid(n: int, n_theta: int, n_h: int, window: int, n_frames: int, exclude: bool,
               seed: int, device, n_images: int = 3, invalid_every: int = 7):
    """Random cells (every invalid_every-th token invalid) of a tiny grid."""
    g = torch.Generator().manual_seed(seed)
    n_cells = n_frames * n_h * n_theta
    cell = torch.randint(0, n_cells, (n,), generator=g)
    cell[::invalid_every] = -1
    image_id = torch.randint(0, n_images, (n,), generator=g)
    return grid_from_cells(cell, image_id, n_theta=n_theta, n_h=n_h, window=window,
                           n_frames=n_frames, exclude_same_image=exclude, device=device)


# (n, n_theta, n_h, window, n_frames, exclude): n_theta = 1, n_h = 1, windows 1 .. 7, grids
# with n_theta <= 2r (the de-duplication), several frames, exclusion off
EDGE_CASES = [
    (40, 1, 1, 1, 1, True),
    (40, 1, 3, 3, 1, False),
    (50, 2, 2, 5, 1, True),
    (50, 3, 4, 7, 2, True),
    (60, 4, 1, 7, 1, False),
    (60, 5, 3, 5, 3, True),
    (70, 9, 2, 3, 2, False),
    (70, 12, 3, 5, 1, True),
]
EDGE_IDS = ["-".join(map(str, c)) for c in EDGE_CASES]


def _check_edge_case(case, device, heads: int = 2, dim: int = 5) -> None:
    n, n_theta, n_h, window, n_frames, exclude = case
    grid = _edge_grid(n, n_theta, n_h, window, n_frames, exclude, seed=n + n_theta, device=device)
    ga = grid_args(grid)
    q, k, v, go = _qkv(n, heads, dim, torch.float32, n_h, device)
    _assert_fp32_close(_triton_fwd_bwd(q, k, v, go, ga, 0.7), _reference(q, k, v, go, ga, 0.7))


def _check_degenerate(device) -> None:
    """All tokens invalid, and T = 0: out 0, lse -inf, zero gradients."""
    for n in (0, 9):
        grid = grid_from_cells([-1] * n, [0] * n, n_theta=4, n_h=2, window=3, device=device)
        q, k, v, go = _qkv(n, 2, 8, torch.float32, 0, device)
        out, lse, *grads = _triton_fwd_bwd(q, k, v, go, grid_args(grid), 0.5)
        assert out.shape == (n, 2, 8) and lse.shape == (n, 2)
        assert torch.equal(out, torch.zeros_like(out))
        assert bool((lse == -math.inf).all())
        for g in grads:
            assert torch.equal(g, torch.zeros_like(g))


def _check_opcheck(device) -> None:
    """opcheck of both operators; under the interpreter without the AOT-dispatch tests
    (wrap_triton hands the interpreter the kernel itself, which AOT tracing cannot record)."""
    grid = _edge_grid(40, 6, 2, 3, 1, True, seed=2, device=device)
    ga = grid_args(grid)
    q, k, v, go = _qkv(40, 2, 8, torch.float32, 3, device)
    q, k, v = (x.requires_grad_(True) for x in (q, k, v))
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    kw = {"test_utils": utils} if tops.interpreting() else {}
    torch.library.opcheck(tops.windowed_attention_fwd_op, (q, k, v, *ga, 0.5), **kw)
    out, lse = tops.windowed_attention_fwd_op(q, k, v, *ga, 0.5)
    torch.library.opcheck(
        tops.windowed_attention_bwd_op,
        (go, q.detach(), k.detach(), v.detach(), out.detach(), lse, *ga, 0.5), **kw
    )


def _interpreter_main() -> None:
    """Everything the interpreter run checks (run by test_interpreter_*, in a subprocess)."""
    assert tops.interpreting(), "TRITON_INTERPRET=1 must be set before triton is imported"
    which = sys.argv[1]
    if which == "edges":
        for case in EDGE_CASES:
            _check_edge_case(case, "cpu", heads=1)
        _check_degenerate("cpu")
    elif which == "rig":
        grid = random_rig_grid(160, 3, 0, n_theta=12, n_h=4, window=3)
        ga = grid_args(grid)
        q, k, v, go = _qkv(160, 2, 20, torch.float32, 0, "cpu")
        _assert_fp32_close(_triton_fwd_bwd(q, k, v, go, ga, 0.3),
                           _reference(q, k, v, go, ga, 0.3))
        _check_opcheck("cpu")
    else:
        raise SystemExit(f"unknown interpreter check {which!r}")


def _run_interpreted(which: str) -> None:
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(REPO)}
    code = "import sys; from tests.test_triton_backend import _interpreter_main; " \
           "_interpreter_main()"
    res = subprocess.run([sys.executable, "-c", code, which], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-6000:]


# ---------------------------------------------------------------------------------------
# CPU: the interpreter and the host-side rules
# ---------------------------------------------------------------------------------------
def test_interpreter_rig_and_opcheck():
    _run_interpreted("rig")


@pytest.mark.slow
def test_interpreter_edge_grids():
    _run_interpreted("edges")


def test_availability_names_the_device():
    reason = tb.availability(torch.device("cpu"))
    assert reason is not None and "CUDA" in reason


@pytest.mark.parametrize(
    ("n", "n_cells", "n_theta", "window"),
    [(92160, 46080, 360, 5), (5760, 46080, 360, 5), (10**6, 46080, 360, 5), (50, 4, 2, 5),
     (50, 6, 6, 5), (50, 24, 8, 3), (0, 10, 10, 3)],
)
def test_strip_layout_rule(n, n_cells, n_theta, window):
    layout = tuning.strip_layout(n, n_cells, n_theta, n_cells // n_theta, window, 48)
    r = (window - 1) // 2
    assert layout.strip == 1 or layout.strip + 2 * r <= n_theta  # never meets itself
    assert layout.strips_per_row * layout.strip >= n_theta
    assert (layout.strips_per_row - 1) * layout.strip < n_theta
    assert layout.n_strips == n_cells // n_theta * layout.strips_per_row
    assert layout.block_n in (16, 32, 64) and layout.block_c == 64
    assert layout.block_m in (16, 32)
    if layout.strip > 1:  # the strips hold at most the target mean occupancy
        assert n * layout.strip <= tuning.STRIP_TARGET_TOKENS * n_cells


def test_block_c_pads_to_a_power_of_two():
    assert [tuning.block_c_of(c) for c in (1, 16, 17, 48, 64, 65, 200, 256)] == [
        16, 16, 32, 64, 64, 128, 256, 256]


def test_pin_config_api():
    cfg = tb.TritonConfig(num_warps=8, num_stages=1)
    layout = tuning.strip_layout(100, 50, 10, 5, 3, 16)
    with tb.pinned_config("fwd", cfg):
        assert tuning.choose_config("fwd", (), layout, (), lambda c: None) == cfg
    # nothing to time (no CUDA tensors): the default, and nothing cached
    assert tuning.choose_config("fwd", ("k",), layout, (), lambda c: None) == (
        tuning.default_config("fwd", layout))
    assert not any(key[1:] == ("k",) for key in tb.tuned_configs())
    with pytest.raises(ValueError, match="kernel"):
        tb.pin_config("attention", cfg)
    with pytest.raises(ValueError, match="num_warps"):
        tb.TritonConfig(num_warps=3)
    with pytest.raises(TypeError, match="config"):
        tb.pin_config("fwd", {"block_m": 16})


def test_bad_inputs_are_clear_errors():
    q = torch.zeros(4, 1, 8, dtype=torch.float64)
    with pytest.raises(TypeError, match="float64"):
        tops.check_inputs(q, q, q)
    q = torch.zeros(4, 1, 257)
    with pytest.raises(ValueError, match="C <= 256"):
        tops.check_inputs(q, q, q)
    q = torch.zeros(4, 1, 8)
    with pytest.raises(TypeError, match="k, v"):
        tops.check_inputs(q, q.half(), q)
    if not tops.interpreting():
        with pytest.raises(ValueError, match="CUDA"):
            tops.check_inputs(q, q, q)


# ---------------------------------------------------------------------------------------
# GPU: accuracy against the reference
# ---------------------------------------------------------------------------------------
# (config, frames, yaw offset in degrees): yawed rigs put the theta seam inside an overlap
RIGS = [("paper", 1, 0.0), ("4x", 1, 45.0), ("paper", 4, 45.0)]
RIG_IDS = [f"{c}-{f}f" + (f"-yaw{y:g}" if y else "") for c, f, y in RIGS]
REFERENCE_ON_GPU_TOKENS = 0  # the float64 reference runs on the GPU


@pytest.fixture(scope="module", params=RIGS, ids=RIG_IDS)
def rig_grid(request):
    if _REASON is not None:
        pytest.skip(_REASON)
    config, n_frames, yaw = request.param
    points, image_id, frame_id = make_rig(config, n_frames=n_frames, seed=3,
                                          yaw_offset_deg=yaw).packed()
    return cdo.build_grid(points.cuda(), image_id.cuda(), frame_id=frame_id.cuda(),
                          n_frames=n_frames, backend="torch")


def _rig_reference(q, k, v, go, ga, scale, n_tokens):
    device = DEV if n_tokens > REFERENCE_ON_GPU_TOKENS else "cpu"
    return _reference(q, k, v, go, ga, scale, device)


@gpu
def test_float32_matches_reference_on_rigs(rig_grid):
    ga, n = grid_args(rig_grid), rig_grid.n_tokens
    q, k, v, go = _qkv(n, 8, 48, torch.float32, 1, DEV)
    got = _triton_fwd_bwd(q, k, v, go, ga, 48**-0.5)
    assert got[0].is_contiguous() and got[0].device.type == "cuda"
    ref = _rig_reference(q, k, v, go, ga, 48**-0.5, n)
    assert torch.isfinite(ref[1]).any()
    _assert_fp32_close(got, ref)


@gpu
@pytest.mark.parametrize("dtype", LOW)
def test_low_precision_within_twice_torch_eager(rig_grid, dtype):
    ga, n = grid_args(rig_grid), rig_grid.n_tokens
    q, k, v, go = _qkv(n, 8, 48, dtype, 2, DEV)
    out, lse, dq, dk, dv = _triton_fwd_bwd(q, k, v, go, ga, 48**-0.5)
    assert out.dtype == dtype and lse.dtype == torch.float32 and dk.dtype == dtype
    ref = _rig_reference(q, k, v, go, ga, 48**-0.5, n)
    eager = eager_padded_attention(q, k, v, go, *torch_ref.window_neighbors(*ga), 48**-0.5)
    for name, g, e, r in zip(("out", "dq", "dk", "dv"), (out, dq, dk, dv), eager,
                             (ref[0], *ref[2:])):
        err, base = rel_err(g, r), rel_err(e, r)
        assert err <= 2e-2 and err <= 2 * base, f"{name}: {err:.2e} vs eager {base:.2e}"


@gpu
@pytest.mark.parametrize("case", EDGE_CASES, ids=EDGE_IDS)
def test_edge_grids(case):
    _check_edge_case(case, DEV, heads=3, dim=24)


@gpu
def test_all_invalid_and_empty():
    _check_degenerate(DEV)


@gpu
@pytest.mark.parametrize(("dim", "heads"), [(1, 3), (33, 2), (48, 8), (128, 2),
                                            (200, 1), (256, 2)])
def test_every_head_dim(dim, heads):
    grid = _edge_grid(600, 16, 4, 5, 2, True, seed=dim, device=DEV, invalid_every=13)
    ga = grid_args(grid)
    q, k, v, go = _qkv(600, heads, dim, torch.float32, dim, DEV)
    _assert_fp32_close(_triton_fwd_bwd(q, k, v, go, ga, dim**-0.5),
                       _reference(q, k, v, go, ga, dim**-0.5))


@gpu
def test_dense_cells_many_key_blocks():
    """Hundreds of tokens per cell: many query tiles and key blocks per strip."""
    grid = _edge_grid(3000, 6, 2, 3, 1, True, seed=9, device=DEV, invalid_every=50)
    ga = grid_args(grid)
    q, k, v, go = _qkv(3000, 2, 32, torch.float32, 9, DEV)
    _assert_fp32_close(_triton_fwd_bwd(q, k, v, go, ga, 0.2), _reference(q, k, v, go, ga, 0.2))


@gpu
def test_non_contiguous_inputs():
    grid = _edge_grid(200, 10, 3, 3, 1, True, seed=4, device=DEV)
    ga = grid_args(grid)
    base = torch.randn(200, 16, 3, device=DEV)
    q, k, v = (base[:, :, i].unflatten(1, (2, 8)) for i in range(3))
    assert not q.is_contiguous()
    out, lse = tb.windowed_attention_fwd(q, k, v, *ga, 0.3)
    want, _ = tb.windowed_attention_fwd(q.contiguous(), k.contiguous(), v.contiguous(), *ga,
                                        0.3)
    assert out.is_contiguous() and torch.equal(out, want)


# ---------------------------------------------------------------------------------------
# GPU: determinism, operators, host synchronisation, graphs, compile
# ---------------------------------------------------------------------------------------
@gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_bit_identical_run_to_run(rig_grid, dtype):
    ga = grid_args(rig_grid)
    q, k, v, go = _qkv(rig_grid.n_tokens, 8, 48, dtype, 5, DEV)
    first = _triton_fwd_bwd(q, k, v, go, ga, 48**-0.5)
    for _ in range(2):
        for a, b in zip(first, _triton_fwd_bwd(q, k, v, go, ga, 48**-0.5)):
            assert torch.equal(a, b)


@gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("n", [300, 4000])
def test_every_tuned_config_bit_identical(dtype, n):
    """Every candidate config of every kernel gives the same bits: tuning never changes a
    result (16-row tiles at 300 tokens, 32-row tiles at 4000)."""
    grid = _edge_grid(n, 8, 3, 3, 1, True, seed=5, device=DEV, invalid_every=11)
    ga = grid_args(grid)
    layout = tuning.strip_layout(n, 24, 8, 3, 3, 16)
    q, k, v, go = _qkv(n, 2, 16, dtype, 1, DEV)
    first = _triton_fwd_bwd(q, k, v, go, ga, 0.25)
    for kernel in tuning.KERNEL_NAMES:
        for config in tuning.candidate_configs(kernel, layout):
            with tb.pinned_config(kernel, config):
                got = _triton_fwd_bwd(q, k, v, go, ga, 0.25)
            for a, b in zip(first, got):
                assert torch.equal(a, b), f"{kernel} {config}"


@gpu
def test_autotune_times_once_and_caches():
    """The first call per key times the candidates and caches one per kernel; later calls
    time nothing; the tuned results equal the untuned ones bit for bit."""
    grid = _edge_grid(500, 20, 4, 5, 1, True, seed=8, device=DEV)
    ga = grid_args(grid)
    q, k, v, go = _qkv(500, 4, 32, torch.bfloat16, 8, DEV)
    untuned = _triton_fwd_bwd(q, k, v, go, ga, 0.2)
    tb.clear_tuning_cache()
    tb.set_autotune(True)
    tuned = _triton_fwd_bwd(q, k, v, go, ga, 0.2)
    cache = tb.tuned_configs()
    assert sorted(key[0] for key in cache) == sorted(tuning.KERNEL_NAMES)
    layout = tuning.strip_layout(500, grid.offsets.numel() - 1, 20, 4, 5, 32)
    for key, config in cache.items():
        assert config in tuning.candidate_configs(key[0], layout)
    _triton_fwd_bwd(q, k, v, go, ga, 0.2)
    assert tb.tuned_configs() == cache
    for a, b in zip(untuned, tuned):
        assert torch.equal(a, b)


@gpu
def test_opcheck_on_cuda_tensors():
    _check_opcheck(DEV)


@gpu
def test_autograd_through_the_operator():
    grid = _edge_grid(300, 10, 3, 5, 1, True, seed=6, device=DEV)
    ga = grid_args(grid)
    q, k, v, go = _qkv(300, 2, 16, torch.float32, 6, DEV)
    q, k, v = (x.requires_grad_(True) for x in (q, k, v))
    out, _ = tb.windowed_attention(q, k, v, *ga, 0.25)
    grads = torch.autograd.grad(out, (q, k, v), go)
    want = _triton_fwd_bwd(q.detach(), k.detach(), v.detach(), go, ga, 0.25)
    assert torch.equal(out, want[0])
    for a, b in zip(grads, want[2:]):
        assert torch.equal(a, b)


def _pipeline(points, image_id, q, k, v, go):
    """bin -> sort -> attention fwd -> bwd through the Triton backend's kernel functions."""
    valid = torch.ones(points.shape[0], dtype=torch.bool, device=points.device)
    frame_id = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
    cell, _ = tb.cylinder_bin(points, frame_id, valid, None, 1, 360, 128)
    order, offsets, _ = tb.bucket_sort(cell, 360 * 128)
    geo = (cell, image_id, order, offsets, 360, 128, 5, True)
    return _triton_fwd_bwd(q, k, v, go, geo, 48**-0.5)


def _pipeline_inputs(seed: int):
    points, image_id, _ = (x.cuda() for x in make_rig("paper", seed=3).packed())
    points = points + 0.05 * seed  # new inputs, new cells
    q, k, v, go = _qkv(points.shape[0], 8, 48, torch.bfloat16, seed, DEV)
    return [points, image_id, q, k, v, go]


@gpu
def test_no_host_sync():
    tb.set_autotune(True)
    inputs = _pipeline_inputs(1)
    _pipeline(*inputs)  # tuning (which times kernels, synchronising) on the first call only
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        _pipeline(*inputs)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()


@gpu
def test_cuda_graph_capture_and_replay_with_new_inputs():
    tb.set_autotune(True)
    static = [x.clone() for x in _pipeline_inputs(1)]
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        _pipeline(*static)  # warm up (compile, tune) outside the capture
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        captured = _pipeline(*static)
    for seed in (2, 3):
        fresh = _pipeline_inputs(seed)
        for dst, src in zip(static, fresh):
            dst.copy_(src)
        graph.replay()
        want = _pipeline(*fresh)
        for a, b in zip(captured, want):
            assert torch.equal(a, b)


@gpu
def test_torch_compile_fullgraph():
    points, image_id, q, k, v, go = _pipeline_inputs(4)
    grid = cdo.build_grid(points, image_id, n_frames=1, backend="torch")
    ga = grid_args(grid)

    def attend(q, k, v, cell, image_id, order, offsets):
        out, _ = tb.windowed_attention(q, k, v, cell, image_id, order, offsets, 360, 128, 5,
                                       True, 48**-0.5)
        return out

    tensors = ga[:4]
    q.requires_grad_(True)
    want = attend(q, k, v, *tensors)  # eager first: tunes and caches the configs
    (dq_want,) = torch.autograd.grad(want, q, go)
    compiled = torch.compile(attend, fullgraph=True)
    got = compiled(q, k, v, *tensors)
    (dq,) = torch.autograd.grad(got, q, go)
    assert torch.equal(got, want) and torch.equal(dq, dq_want)
