"""crossdepth_ops.nn: CrossImageAttention, CameraRayEmbedding, CAMFusion."""

from __future__ import annotations

import copy
import math

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.nn import CameraRayEmbedding, CAMFusion, CrossImageAttention
from crossdepth_ops.rigs import make_rig

from .helpers import brute_candidates, rel_err, seam_crossing_pairs

GRID = {"n_theta": 36, "n_h": 8, "window": 3}


def _rig_points(b: int = 2) -> torch.Tensor:
    """(B, 6, 3, 5) token points of a synthetic rig, subsampled for speed. The rig is turned
    by 45 degrees, so that candidate pairs cross the theta = +-pi seam of the grid."""
    rig = make_rig("paper", n_frames=b, seed=1, yaw_offset_deg=45.0)
    return rig.points[:, :, ::8, ::8].contiguous()


def _reference(
    module: CrossImageAttention, x: torch.Tensor, grid: cdo.CylinderGrid
) -> torch.Tensor:
    """Token-by-token attention over the brute-force candidate lists, packing by hand."""
    b, n, f, hp, wp = x.shape
    index = [
        (bi, ni, i, j) for bi in range(b) for ni in range(n) for i in range(hp) for j in range(wp)
    ]
    tokens = torch.stack([x[bi, ni, :, i, j] for bi, ni, i, j in index])  # (T, F)
    q, k, v = module.qkv(tokens).view(len(index), 3, module.num_heads, -1).unbind(1)
    lists = brute_candidates(grid)
    attn = torch.zeros_like(q)
    for t in range(len(index)):
        cand = torch.tensor(lists[t], dtype=torch.int64)
        if cand.numel():
            s = torch.einsum("hc,jhc->hj", q[t], k[cand]) / math.sqrt(module.head_dim)
            attn[t] = torch.einsum("hj,jhc->hc", s.softmax(-1), v[cand])
    out = module.proj(attn.reshape(len(index), f))
    return out.view(b, n, hp, wp, f).permute(0, 1, 4, 2, 3)  # index runs over (b, n, i, j)


def test_cross_image_attention_matches_token_reference() -> None:
    torch.manual_seed(0)
    points = _rig_points()  # B = 2, N = 6, odd 3 x 5 token grid
    module = CrossImageAttention(16, num_heads=4, backend="torch", **GRID).double()
    x = torch.randn(2, 6, 16, 3, 5, dtype=torch.float64)
    grid = cdo.build_grid(points.double(), None, backend="torch", **GRID)
    assert seam_crossing_pairs(grid) > 0
    out = module(x, grid=grid)
    assert out.shape == x.shape and out.is_contiguous()
    ref = _reference(module, x, grid)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    # The same grid built by the module from the points.
    torch.testing.assert_close(module(x, points=points.double()), out, rtol=0, atol=0)
    # Queries without candidates output proj.bias (their attention is 0).
    empty = torch.tensor([not c for c in brute_candidates(grid)]).view(2, 6, 3, 5)
    assert empty.any() and not empty.all()
    tokens = out.permute(0, 1, 3, 4, 2)[empty]
    torch.testing.assert_close(tokens, module.proj.bias.expand_as(tokens))


def test_cross_image_attention_gradients_and_float32() -> None:
    """float32 gradients of the input and of every parameter against the float64 gradients
    of the token-by-token reference (docs/spec.md's float32 bound)."""
    torch.manual_seed(0)
    module = CrossImageAttention(16, num_heads=2, backend="torch", **GRID)
    reference = copy.deepcopy(module).double()
    x = torch.randn(2, 6, 16, 3, 5, requires_grad=True)
    weight = torch.randn(2, 6, 16, 3, 5)
    points = _rig_points()
    out = module(x, points=points)
    assert out.dtype == torch.float32
    (out * weight).sum().backward()
    x64 = x.detach().double().requires_grad_()
    grid = cdo.build_grid(points, None, backend="torch", **GRID)
    ref = _reference(reference, x64, grid)
    (ref * weight.double()).sum().backward()
    assert rel_err(out, ref) <= 1e-5
    assert rel_err(x.grad, x64.grad) <= 1e-5
    ref_params = dict(reference.named_parameters())
    for name, p in module.named_parameters():
        assert rel_err(p.grad, ref_params[name].grad) <= 1e-5, name


def test_cross_image_attention_bad_inputs() -> None:
    module = CrossImageAttention(16, num_heads=4, backend="torch", **GRID)
    points = _rig_points()
    x = torch.randn(2, 6, 16, 3, 5)
    grid = cdo.build_grid(points, None, backend="torch", **GRID)
    with pytest.raises(ValueError, match="divisible"):
        CrossImageAttention(10, num_heads=4)
    with pytest.raises(ValueError, match="grid has 180 tokens but x has"):
        module(x[:, :5], grid=grid)
    with pytest.raises(ValueError, match="exactly one"):
        module(x, grid=grid, points=points)
    with pytest.raises(ValueError, match="exactly one"):
        module(x)
    with pytest.raises(ValueError, match=r"F=16"):
        module(torch.randn(2, 6, 8, 3, 5), grid=grid)
    with pytest.raises(ValueError, match="points must have shape"):
        module(x, points=points[:, :, :2])
    with pytest.raises(TypeError, match="floating"):
        module(x.long(), grid=grid)
    with pytest.raises(TypeError, match="CylinderGrid"):
        module(x, grid=points)
    text = repr(module)
    assert (
        "dim=16, num_heads=4, head_dim=4, window=3, n_theta=36, n_h=8" in text
        and "backend='torch'" in text
    )


def test_camera_ray_embedding_hand_worked() -> None:
    # patch 16, f = 16, principal point (16, 8): the 1 x 2 token centres sit at pixels
    # (8, 8) and (24, 8), rays (-0.5, 0, 1) / sqrt(1.25) and (0.5, 0, 1) / sqrt(1.25).
    k = torch.tensor([[16.0, 0.0, 16.0], [0.0, 16.0, 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    emb = CameraRayEmbedding(num_freqs=2)
    assert emb.out_channels == 15 and CameraRayEmbedding().out_channels == 69
    out = emb(k.expand(1, 1, 3, 3), 1, 2, 16)
    assert out.shape == (1, 1, 15, 1, 2)
    r = 1.0 / math.sqrt(1.25)
    for j, sign in enumerate((-1.0, 1.0)):
        d = [sign * 0.5 * r, 0.0, r]
        expected = list(d)
        for freq in (math.pi, 2.0 * math.pi):
            expected += [math.sin(freq * c) for c in d] + [math.cos(freq * c) for c in d]
        torch.testing.assert_close(out[0, 0, :, 0, j], torch.tensor(expected, dtype=torch.float64))
    no_input = CameraRayEmbedding(num_freqs=2, include_input=False)(k.expand(1, 1, 3, 3), 1, 2, 16)
    torch.testing.assert_close(no_input, out[:, :, 3:])
    with pytest.raises(ValueError, match="num_freqs"):
        CameraRayEmbedding(num_freqs=-1)


def test_camera_ray_embedding_rig_shapes() -> None:
    rig = make_rig("paper", n_frames=2)
    out = CameraRayEmbedding()(rig.intrinsics, 3, 5, 128)  # a 384 x 640 image in 3 x 5 tokens
    assert out.shape == (2, 6, 69, 3, 5) and out.dtype == torch.float32
    torch.testing.assert_close(out[:, :, :3].norm(dim=2), torch.ones(2, 6, 3, 5))


def test_cam_fusion() -> None:
    # Hand-set 3x3 kernels over [x ; emb] (2 + 3 channels): output 0 = x_1 + 2 emb_0 at the
    # same token + 0.5; output 1 = 3 emb_2 of the token above (0 in the first row, padding)
    # - 1. Each image is convolved on its own.
    fusion = CAMFusion(2, 3)
    with torch.no_grad():
        fusion.conv.weight.zero_()
        fusion.conv.weight[0, 1, 1, 1] = 1.0
        fusion.conv.weight[0, 2, 1, 1] = 2.0
        fusion.conv.weight[1, 4, 0, 1] = 3.0
        fusion.conv.bias.copy_(torch.tensor([0.5, -1.0]))
    torch.manual_seed(0)
    x = torch.randn(2, 6, 2, 3, 5)
    emb = torch.randn(2, 6, 3, 3, 5, dtype=torch.float64)
    out = fusion(x, emb)
    assert out.shape == x.shape and out.dtype == torch.float32
    e = emb.float()
    torch.testing.assert_close(out[:, :, 0], x[:, :, 1] + 2.0 * e[:, :, 0] + 0.5)
    above = torch.cat([torch.zeros_like(e[:, :, 2, :1]), e[:, :, 2, :-1]], dim=2)
    torch.testing.assert_close(out[:, :, 1], 3.0 * above - 1.0)
    with pytest.raises(ValueError, match="emb must have shape"):
        fusion(x, emb[:, :5])
    with pytest.raises(ValueError, match="x must have shape"):
        fusion(x[:, :, :1], emb)
    assert "dim=2, embed_dim=3" in repr(fusion)
