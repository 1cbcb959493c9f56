"""windowed_attention: forward/LSE, empty and invalid queries, gradients (docs/spec.md 4)."""

from __future__ import annotations

import math

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.rigs import make_rig

from .helpers import (
    SHAPE_FAMILIES,
    brute_candidates,
    candidate_mask,
    dense_attention,
    dense_cell_grid,
    dense_reference,
    grid_from_cells,
    grid_oracle,
    list_attention,
    random_rig_grid,
    rel_err,
    seam_crossing_pairs,
    shape_family_grid,
)

# Relative Frobenius error allowed against the float64 references: docs/spec.md's bound for
# float32; float64 sums the same few terms in another order (a few ulps).
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}


def _qkv(n, h, c, dtype, seed, requires_grad=False):
    g = torch.Generator().manual_seed(seed)
    return [
        torch.randn(n, h, c, generator=g, dtype=dtype).requires_grad_(requires_grad)
        for _ in range(3)
    ]


def test_hand_worked(cpu_backend):
    # n_theta 8, n_h 1, window 3. Query 0 (u 0, img 0) sees tokens 1 (u 1) and 2 (u 7).
    grid = grid_from_cells(
        [0, 1, 7, 4], [0, 1, 2, 3], n_theta=8, n_h=1, window=3, backend=cpu_backend
    )
    q = torch.zeros(4, 1, 2, dtype=torch.float64)
    k = torch.zeros_like(q)
    v = torch.zeros_like(q)
    q[0, 0] = torch.tensor([1.0, 0.0])
    k[1, 0] = torch.tensor([2.0, 0.0])
    k[2, 0] = torch.tensor([0.0, 5.0])
    v[1, 0] = torch.tensor([1.0, 2.0])
    v[2, 0] = torch.tensor([3.0, -1.0])
    out, lse = cdo.windowed_attention(
        q, k, v, grid, scale=1.0, return_lse=True, backend=cpu_backend
    )
    w1, w2 = math.exp(2.0), math.exp(0.0)
    expect = (w1 * torch.tensor([1.0, 2.0]) + w2 * torch.tensor([3.0, -1.0])) / (w1 + w2)
    torch.testing.assert_close(out[0, 0], expect.double())
    assert lse[0, 0].item() == pytest.approx(math.log(w1 + w2))
    # Token 3 (u 4) has no candidate: out 0, lse -inf.
    assert out[3].abs().sum() == 0 and lse[3, 0] == -math.inf
    # Token 1 (u 1) sees token 0 only (u 0; token 2 at u 7 is two columns away).
    torch.testing.assert_close(out[1], v[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("exclude", [True, False])
def test_random_rigs_match_dense_reference(cpu_backend, dtype, exclude):
    grid = random_rig_grid(
        400, 5, 1, n_theta=16, n_h=5, n_frames=2, exclude_same_image=exclude, backend=cpu_backend
    )
    q, k, v = _qkv(400, 3, 8, dtype, 2)
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=cpu_backend)
    ref_out, ref_lse = dense_reference(q, k, v, grid)
    assert out.dtype == dtype and out.is_contiguous()
    assert lse.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert rel_err(out, ref_out) <= TOL[dtype]
    finite = torch.isfinite(ref_lse)
    assert torch.equal(torch.isfinite(lse), finite)
    assert finite.any() and (~finite).any()
    assert rel_err(lse[finite], ref_lse[finite]) <= TOL[dtype]


def test_invalid_and_empty_queries_get_zero_output_and_gradient(cpu_backend):
    grid = grid_from_cells(
        [0, -1, 3, 0, 0], [0, 0, 1, 1, 2], n_theta=8, n_h=1, window=1, backend=cpu_backend
    )
    q, k, v = _qkv(5, 2, 4, torch.float64, 3, requires_grad=True)
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=cpu_backend)
    # Tokens 0, 3, 4 share cell 0 across images; token 1 is invalid; token 2 is alone.
    assert torch.isfinite(lse[[0, 3, 4]]).all()
    assert (lse[[1, 2]] == -math.inf).all()
    assert out[[1, 2]].abs().sum() == 0
    out.backward(torch.randn_like(out))
    for grad in (q.grad, k.grad, v.grad):
        assert grad[[1, 2]].abs().sum() == 0
        assert (grad[[0, 3, 4]].abs().sum(dim=(1, 2)) > 0).all()


def test_gradcheck_float64(cpu_backend):
    grid = random_rig_grid(60, 3, 4, n_theta=6, n_h=3, window=3, backend=cpu_backend)
    q, k, v = _qkv(60, 2, 3, torch.float64, 5, requires_grad=True)
    assert cdo.window_neighbors(grid)[1].numel() > 0

    def f(q, k, v):
        return cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)

    assert torch.autograd.gradcheck(f, (q, k, v), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_gradients_match_dense_reference(cpu_backend):
    grid = random_rig_grid(300, 4, 6, n_theta=10, n_h=4, backend=cpu_backend)
    q, k, v = _qkv(300, 2, 8, torch.float32, 7, requires_grad=True)
    g = torch.randn(300, 2, 8)
    cdo.windowed_attention(q, k, v, grid, backend=cpu_backend).backward(g)
    q64, k64, v64 = (x.detach().double().requires_grad_() for x in (q, k, v))
    out64, _ = dense_attention(q64, k64, v64, candidate_mask(brute_candidates(grid)))
    out64.backward(g.double())
    for ours, theirs in ((q.grad, q64.grad), (k.grad, k64.grad), (v.grad, v64.grad)):
        assert rel_err(ours, theirs) <= 1e-5


def test_non_contiguous_inputs(cpu_backend):
    grid = random_rig_grid(200, 3, 8, backend=cpu_backend)
    base = torch.randn(3, 200, 4, 8, dtype=torch.float64)
    q, k, v = (base[i].transpose(0, 1).contiguous().transpose(0, 1) for i in range(3))
    q_nc = torch.randn(200, 8, 4, dtype=torch.float64).transpose(1, 2)
    assert not q_nc.is_contiguous()
    out = cdo.windowed_attention(q_nc, k, v, grid, backend=cpu_backend)
    ref = cdo.windowed_attention(q_nc.contiguous(), k, v, grid, backend=cpu_backend)
    assert out.is_contiguous() and torch.equal(out, ref)


def test_deterministic_forward_and_backward(cpu_backend):
    grid = random_rig_grid(500, 4, 10, backend=cpu_backend)
    results = []
    for _ in range(2):
        q, k, v = _qkv(500, 2, 8, torch.float32, 11, requires_grad=True)
        out = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
        out.backward(torch.ones_like(out))
        results.append((out, q.grad, k.grad, v.grad))
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_default_scale_is_inverse_sqrt_head_dim(cpu_backend):
    grid = random_rig_grid(200, 3, 12, backend=cpu_backend)
    q, k, v = _qkv(200, 2, 16, torch.float64, 13)
    a = cdo.windowed_attention(q, k, v, grid, backend=cpu_backend)
    b = cdo.windowed_attention(q, k, v, grid, scale=0.25, backend=cpu_backend)
    assert torch.equal(a, b)


def test_chunking_does_not_change_results(monkeypatch):
    from crossdepth_ops.backends.torch_ref import window, windowed_attention

    grid = random_rig_grid(400, 3, 14, n_theta=8, n_h=3)
    q, k, v = _qkv(400, 2, 4, torch.float64, 15)
    full = cdo.windowed_attention(q, k, v, grid, backend="torch")
    monkeypatch.setattr(windowed_attention, "CHUNK_ELEMENTS", 64)
    assert window.CHUNK_ELEMENTS != 64  # only the attention module's budget changes
    small = cdo.windowed_attention(q, k, v, grid, backend="torch")
    assert rel_err(small, full) < 1e-14


def _fwd_bwd(q, k, v, grid, grad_out, backend):
    """(out, lse, dq, dk, dv) of the op on fresh leaves."""
    q, k, v = (x.detach().requires_grad_() for x in (q, k, v))
    out, lse = cdo.windowed_attention(q, k, v, grid, return_lse=True, backend=backend)
    out.backward(grad_out)
    return out, lse, q.grad, k.grad, v.grad


def _reference_fwd_bwd(q, k, v, attend, grad_out):
    """(out, lse, dq, dk, dv) in float64 from ``attend(q, k, v) -> (out, lse)``."""
    q, k, v = (x.detach().double().requires_grad_() for x in (q, k, v))
    out, lse = attend(q, k, v)
    out.backward(grad_out.double())
    return out, lse, q.grad, k.grad, v.grad


def _assert_matches(got, want, dtype):
    for name, a, b in zip(("out", "dq", "dk", "dv"), (got[0], *got[2:]), (want[0], *want[2:])):
        assert rel_err(a, b) <= TOL[dtype], f"{name} {dtype}: {rel_err(a, b):.2e}"
    finite = torch.isfinite(want[1])
    assert torch.equal(torch.isfinite(got[1]), finite) and finite.any()
    assert rel_err(got[1][finite], want[1][finite]) <= TOL[dtype]


@pytest.mark.parametrize("exclude", [True, False])
@pytest.mark.parametrize("family", list(SHAPE_FAMILIES))
def test_shape_families_match_dense_reference(cpu_backend, family, exclude):
    """The forward, lse and gradients on every shape family the fast backends are tested on
    (their oracle is the torch reference), against float64 attention under the brute-force
    pair mask."""
    n, n_theta, _, window, _ = SHAPE_FAMILIES[family]
    grid = shape_family_grid(family, exclude_same_image=exclude, backend=cpu_backend)
    mask = candidate_mask(brute_candidates(grid))
    for dtype in (torch.float64, torch.float32):
        q, k, v = _qkv(n, 2, 4, dtype, n_theta + window)
        go = torch.randn(n, 2, 4, dtype=dtype)
        got = _fwd_bwd(q, k, v, grid, go, cpu_backend)
        want = _reference_fwd_bwd(q, k, v, lambda q, k, v: dense_attention(q, k, v, mask), go)
        _assert_matches(got, want, dtype)


# Small versions of the shape families, for gradcheck: (tokens, n_theta, n_h, window, frames).
GRADCHECK_FAMILIES = {
    "w7": (24, 6, 3, 7, 1),
    "w31": (24, 64, 32, 31, 1),
    "n_theta1-n_h1": (12, 1, 1, 5, 1),
    "n_h1": (20, 9, 1, 3, 1),
    "n_theta3-w5": (20, 3, 2, 5, 1),
    "3frames": (30, 4, 2, 3, 3),
}


@pytest.mark.parametrize("exclude", [True, False])
@pytest.mark.parametrize("family", list(GRADCHECK_FAMILIES))
def test_gradcheck_shape_families(family, exclude):
    """Finite differences of the torch reference over q, k and v in every regime (float64)."""
    n, n_theta, n_h, window, n_frames = GRADCHECK_FAMILIES[family]
    grid = dense_cell_grid(
        n, n_theta, n_h, window, n_frames, seed=n * window, exclude_same_image=exclude
    )
    assert sum(map(len, brute_candidates(grid))) > n  # several candidates per query
    q, k, v = _qkv(n, 2, 2, torch.float64, n + window, requires_grad=True)

    def f(q, k, v):
        return cdo.windowed_attention(q, k, v, grid, backend="torch")

    assert torch.autograd.gradcheck(f, (q, k, v), eps=1e-6, atol=1e-8, rtol=1e-6, fast_mode=True)


@pytest.fixture(scope="module")
def yawed_rig_grid():
    """The 2x rig turned by 45 degrees (its theta = +-pi seam inside a camera overlap)."""
    points, image_id, _ = make_rig("2x", 1, seed=0, yaw_offset_deg=45.0).packed()
    grid = cdo.build_grid(points, image_id, backend="torch")
    return grid, grid_oracle(grid)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_yawed_rig_matches_oracle_reference(cpu_backend, yawed_rig_grid, dtype):
    """Attention on a rig with thousands of pairs across the seam, forward and backward,
    against float64 attention over the cell oracle's lists."""
    grid, lists = yawed_rig_grid
    assert seam_crossing_pairs(grid) >= 2_000
    n = grid.n_tokens
    q, k, v = _qkv(n, 2, 8, dtype, 21)
    go = torch.randn(n, 2, 8, dtype=dtype)
    got = _fwd_bwd(q, k, v, grid, go, cpu_backend)
    want = _reference_fwd_bwd(q, k, v, lambda q, k, v: list_attention(q, k, v, lists), go)
    _assert_matches(got, want, dtype)
