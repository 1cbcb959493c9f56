"""crossdepth_ops.models: ViT encoder, DPT decoder and the two-pass CrossDepthNet (tiny, CPU)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from crossdepth_ops.geometry import lift_depth
from crossdepth_ops.models import (
    CrossDepthNet,
    DPTDecoder,
    LoRALinear,
    VisionTransformer,
    crossdepth,
    vit_s16,
)
from crossdepth_ops.rigs import make_rig

N_CAMS = 6


def _tiny_net(lora_rank: int = 0, **kwargs: object) -> CrossDepthNet:
    encoder = VisionTransformer(
        img_size=64, embed_dim=32, depth=2, num_heads=2, lora_rank=lora_rank
    )
    return CrossDepthNet(
        encoder,
        max_depth=80.0,
        n_theta=36,
        n_h=8,
        num_freqs=4,
        backend="torch",
        num_heads=4,
        decoder_features=16,
        decoder_channels=(8, 16, 16, 32),
        **kwargs,
    )


def _inputs(b: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Images (B, 6, 3, H, W) and the synthetic rig's cameras, intrinsics scaled to (H, W)."""
    rig = make_rig("paper", n_frames=b, patch=2)  # 48 x 80 images
    scale = torch.tensor([w / 80.0, h / 48.0, 1.0]).view(3, 1)
    torch.manual_seed(0)
    return torch.rand(b, N_CAMS, 3, h, w), rig.intrinsics * scale, rig.cam_to_ego


def test_vit_shapes_and_layers() -> None:
    vit = VisionTransformer(img_size=64, embed_dim=32, depth=4, num_heads=2)
    feats = vit(torch.rand(3, 3, 80, 48))  # odd 5 x 3 token grid, interpolated position embedding
    assert len(feats) == 4 and all(f.shape == (3, 32, 5, 3) for f in feats)
    assert vit.out_indices == (0, 1, 2, 3)
    assert vit_s16().out_indices == (2, 5, 8, 11)
    with pytest.raises(ValueError, match="multiple of patch_size 16"):
        vit(torch.rand(1, 3, 40, 48))


def test_vit_loads_timm_style_state_dict(tmp_path) -> None:
    torch.manual_seed(0)
    src = VisionTransformer(img_size=32, embed_dim=32, depth=2, num_heads=2)
    state = {f"module.{k}": v for k, v in src.state_dict().items()}
    state["head.weight"] = torch.zeros(10, 32)  # a classifier, ignored
    path = tmp_path / "vit.pth"
    torch.save({"model": state}, path)
    dst = VisionTransformer(img_size=32, embed_dim=32, depth=2, num_heads=2, lora_rank=2)
    dst.load_pretrained(path)
    x = torch.rand(2, 3, 48, 32)
    for a, b in zip(src(x), dst(x), strict=True):
        torch.testing.assert_close(a, b)  # LoRA starts as the identity update
    bigger = VisionTransformer(img_size=64, embed_dim=32, depth=2, num_heads=2)
    bigger.load_pretrained(path)  # 2 x 2 -> 4 x 4 position grid
    assert bigger.pos_embed.shape == (1, 17, 32)
    torch.testing.assert_close(bigger.cls_token, src.cls_token)
    del state["module.norm.weight"]
    with pytest.raises(KeyError, match="norm.weight"):
        dst.load_pretrained(state)


def test_lora_linear() -> None:
    torch.manual_seed(0)
    layer = LoRALinear(8, 6, rank=2, alpha=4.0)
    x = torch.randn(3, 8)
    torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias))
    with torch.no_grad():
        layer.lora_b.fill_(0.1)
    delta = 2.0 * (x @ layer.lora_a.T) @ layer.lora_b.T  # alpha / rank = 2
    torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias) + delta)


def test_dpt_decoder_odd_sizes_and_range() -> None:
    torch.manual_seed(0)
    dec = DPTDecoder(32, 16, (8, 16, 16, 32), max_depth=80.0, min_depth=0.5)
    layers = [torch.randn(2, 32, 5, 7) for _ in range(4)]
    depth = dec(layers, (80, 112))
    assert depth.shape == (2, 1, 80, 112)
    assert depth.min() >= 0.5 and depth.max() <= 80.0 and depth.std() > 0
    with pytest.raises(ValueError, match="4 token maps"):
        dec(layers[:3], (80, 112))


@pytest.mark.parametrize(("b", "h", "w"), [(1, 48, 80), (2, 80, 112)])
def test_crossdepth_shapes(b: int, h: int, w: int) -> None:
    net = _tiny_net()
    images, k, t = _inputs(b, h, w)
    out = net(images, k, t, return_all=True)
    assert out.depth.shape == (b, N_CAMS, 1, h, w)
    assert out.prelim_depth.shape == (b, N_CAMS, 1, h, w)
    assert out.grid.n_tokens == b * N_CAMS * (h // 16) * (w // 16)
    assert out.grid.n_frames == b
    assert (out.depth > 0).all() and (out.depth <= 80.0).all()
    torch.testing.assert_close(net(images, k, t), out.depth)


def test_gradients_reach_every_trainable_parameter() -> None:
    net = _tiny_net()
    images, k, t = _inputs(1, 48, 80)
    net(images, k, t).log().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_frozen_encoder_with_lora() -> None:
    net = _tiny_net(lora_rank=2, freeze_encoder=True)
    images, k, t = _inputs(1, 48, 80)
    net(images, k, t).log().mean().backward()
    for name, p in net.named_parameters():
        if name.startswith("encoder.") and ".lora_" not in name:
            assert not p.requires_grad and p.grad is None, name
        elif name.endswith("lora_a"):
            # B = 0 at init makes A's first gradient exactly 0; it must still be tracked.
            assert p.grad is not None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    frozen = _tiny_net(freeze_encoder=True)
    assert not any(p.requires_grad for p in frozen.encoder.parameters())
    frozen(images, k, t).mean().backward()
    assert frozen.decoder.head["conv3"].weight.grad is not None


def test_second_pass_grid_comes_from_first_pass_depth(monkeypatch: pytest.MonkeyPatch) -> None:
    net = _tiny_net()
    images, k, t = _inputs(1, 48, 80)
    seen: list[torch.Tensor] = []
    real_build_grid = crossdepth.build_grid

    def spy(points: torch.Tensor, image_id: None, **kwargs: object):
        seen.append(points.detach().clone())
        return real_build_grid(points, image_id, **kwargs)

    monkeypatch.setattr(crossdepth, "build_grid", spy)
    out = net(images, k, t, return_all=True)
    assert len(seen) == 1  # one grid, shared by the four attention layers
    token_depth = F.avg_pool2d(out.prelim_depth.flatten(0, 1), 16).view(1, N_CAMS, 3, 5)
    torch.testing.assert_close(seen[0], lift_depth(token_depth, k, t, 16))

    # Replace the pass-1 depth by a constant 4 m: the grid, and so the output, must change.
    real_decode = net.decoder.forward
    calls = []

    def decode(layers: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        calls.append(len(calls))
        depth = real_decode(layers, size)
        return torch.full_like(depth, 4.0) if len(calls) == 1 else depth

    monkeypatch.setattr(net.decoder, "forward", decode)
    changed = net(images, k, t)
    torch.testing.assert_close(seen[1], lift_depth(torch.full_like(token_depth, 4.0), k, t, 16))
    assert (changed - out.depth).abs().max() > 1e-4


def test_training_steps_lower_supervised_loss() -> None:
    torch.manual_seed(0)
    rig = make_rig("paper", patch=2)  # 48 x 80 images, z-depth per 2 x 2 pixels
    gt = F.interpolate(rig.depth, scale_factor=2.0, mode="nearest")  # (1, 6, 48, 80)
    # Images that carry the depth, so that there is something to learn.
    images = torch.stack([torch.exp(-gt / 10.0), torch.exp(-gt / 40.0), gt / 80.0], dim=2)
    net = _tiny_net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        pred = net(images, rig.intrinsics, rig.cam_to_ego)[:, :, 0]
        loss = (pred.log() - gt.log()).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-3:]) < 0.7 * losses[0], losses


def test_bad_inputs() -> None:
    net = _tiny_net()
    images, k, t = _inputs(1, 48, 80)
    with pytest.raises(ValueError, match=r"intrinsics must have shape \(B, N, 3, 3\)"):
        net(images, k[:, :5], t)
    with pytest.raises(ValueError, match=r"intrinsics must have shape \(B, N, 3, 3\)"):
        net(images, k[..., :2], t)
    with pytest.raises(ValueError, match=r"cam_to_ego must have shape \(B, N, 4, 4\)"):
        net(images, k, t[:, :5])
    with pytest.raises(ValueError, match=r"cam_to_ego must have shape"):
        net(images, k, t[..., :3, :])
    with pytest.raises(ValueError, match=r"images must have shape \(B, N, 3, H, W\)"):
        net(images[0], k, t)
    with pytest.raises(ValueError, match="multiples of the patch size 16"):
        net(images[..., :40], k, t)
    with pytest.raises(TypeError, match="images must have a floating dtype"):
        net((images * 255).to(torch.uint8), k, t)
    with pytest.raises(TypeError, match="intrinsics must have a floating dtype"):
        net(images, k.long(), t)
    with pytest.raises(TypeError, match="cam_to_ego must be a torch.Tensor"):
        net(images, k, t.numpy())
    with pytest.raises(ValueError, match="encoder must be one of"):
        CrossDepthNet("vit_x")
    with pytest.raises(ValueError, match="lora_rank"):
        CrossDepthNet(VisionTransformer(embed_dim=32, depth=1, num_heads=2), lora_rank=2)
