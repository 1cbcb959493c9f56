"""crossdepth_ops.nn: CrossImageAttention, CameraRayEmbedding, CAMFusion."""

from __future__ import annotations

import math

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.nn import CameraRayEmbedding, CAMFusion, CrossImageAttention
from crossdepth_ops.rigs import make_rig

GRID = {"n_theta": 36, "n_h": 8, "window": 3}


def _rig_points(b: int = 2) -> torch.Tensor:
    """(B, 6, 3, 5) token points of a synthetic rig, subsampled for speed."""
    rig = make_rig("paper", n_frames=b, seed=1)
    return rig.points[:, :, ::8, ::8].contiguous()


def _reference(
    module: CrossImageAttention, x: torch.Tensor, grid: cdo.CylinderGrid
) -> torch.Tensor:
    """Token-by-token attention over the explicit neighbour lists, packing by hand."""
    b, n, f, hp, wp = x.shape
    index = [
        (bi, ni, i, j) for bi in range(b) for ni in range(n) for i in range(hp) for j in range(wp)
    ]
    tokens = torch.stack([x[bi, ni, :, i, j] for bi, ni, i, j in index])  # (T, F)
    q, k, v = module.qkv(tokens).view(len(index), 3, module.num_heads, -1).unbind(1)
    nbr_offsets, nbr_index = cdo.window_neighbors(grid, backend="torch")
    attn = torch.zeros_like(q)
    for t in range(len(index)):
        cand = nbr_index[nbr_offsets[t] : nbr_offsets[t + 1]]
        if cand.numel():
            s = torch.einsum("hc,jhc->hj", q[t], k[cand]) / math.sqrt(module.head_dim)
            attn[t] = torch.einsum("hj,jhc->hc", s.softmax(-1), v[cand])
    out = module.proj(attn.reshape(len(index), f))
    ref = torch.empty_like(x)
    for t, (bi, ni, i, j) in enumerate(index):
        ref[bi, ni, :, i, j] = out[t]
    return ref


def test_cross_image_attention_matches_token_reference() -> None:
    torch.manual_seed(0)
    points = _rig_points()  # B = 2, N = 6, odd 3 x 5 token grid
    module = CrossImageAttention(16, num_heads=4, backend="torch", **GRID).double()
    x = torch.randn(2, 6, 16, 3, 5, dtype=torch.float64)
    grid = cdo.build_grid(points.double(), None, backend="torch", **GRID)
    out = module(x, grid=grid)
    assert out.shape == x.shape and out.is_contiguous()
    ref = _reference(module, x, grid)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    # The same grid built by the module from the points.
    torch.testing.assert_close(module(x, points=points.double()), out, rtol=0, atol=0)
    # Queries without candidates output proj.bias (their attention is 0).
    nbr_offsets, _ = cdo.window_neighbors(grid, backend="torch")
    empty = (nbr_offsets.diff() == 0).view(2, 6, 3, 5)
    assert empty.any() and not empty.all()
    tokens = out.permute(0, 1, 3, 4, 2)[empty]
    torch.testing.assert_close(tokens, module.proj.bias.expand_as(tokens))


def test_cross_image_attention_gradients_and_float32() -> None:
    torch.manual_seed(0)
    module = CrossImageAttention(16, num_heads=2, backend="torch", **GRID)
    x = torch.randn(2, 6, 16, 3, 5, requires_grad=True)
    module(x, points=_rig_points()).square().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in module.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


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
    torch.manual_seed(0)
    fusion = CAMFusion(8, 15)
    x = torch.randn(2, 6, 8, 3, 5)
    emb = torch.randn(2, 6, 15, 3, 5, dtype=torch.float64)
    out = fusion(x, emb)
    assert out.shape == x.shape and out.dtype == torch.float32
    expected = fusion.conv(torch.cat([x, emb.float()], 2).flatten(0, 1)).view_as(out)
    torch.testing.assert_close(out, expected)
    assert not torch.allclose(fusion(x, emb + 1.0), out)
    with pytest.raises(ValueError, match="emb must have shape"):
        fusion(x, emb[:, :5])
    with pytest.raises(ValueError, match="x must have shape"):
        fusion(x[:, :, :4], emb)
    assert "dim=8, embed_dim=15" in repr(fusion)
