"""DPT decoder: four ViT token layers -> a four-scale pyramid -> full-resolution metric depth.

After Ranftl et al., "Vision Transformers for Dense Prediction" (reassemble, fusion blocks
with residual conv units, upsampling head), with a sigmoid-scaled metric-depth output as in
self-supervised surround-depth networks.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DPTDecoder"]


class _ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _FusionBlock(nn.Module):
    """out = upsample(conv1x1(rcu2(x + rcu1(skip))), size).

    DPT upsamples before the 1x1 conv; a 1x1 conv commutes with bilinear interpolation
    (whose weights sum to 1), so convolving first gives the same result at a quarter of the
    cost and memory.
    """

    def __init__(self, features: int, has_skip: bool = True) -> None:
        super().__init__()
        # The coarsest block has no finer input to merge, so no unit for it.
        self.rcu1 = _ResidualConvUnit(features) if has_skip else None
        self.rcu2 = _ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(
        self, x: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int]
    ) -> torch.Tensor:
        if self.rcu1 is not None:
            x = x + self.rcu1(skip)
        x = self.out_conv(self.rcu2(x))
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class DPTDecoder(nn.Module):
    r"""Decode four ViT token layers to metric depth.

    Reassemble: token layer k (B', D, Hp, Wp) -> 1x1 conv to ``out_channels[k]`` -> resample
    to 1/4, 1/8, 1/16, 1/32 of the image (4x and 2x transposed conv, identity, stride-2 3x3
    conv, for patch 16) -> 3x3 conv to ``features``. Fusion: from the coarsest level, each
    block adds the next finer level (through a residual conv unit), refines, and upsamples
    to that level's size (so odd token grids work); the last goes to 1/2. Head: 3x3 conv,
    3x3 conv + ReLU, bilinear upsampling to (H, W), 1x1 conv, then

        depth = min_depth + (max_depth - min_depth) * sigmoid(logit)

    Args:
        embed_dim: channels D of the token layers.
        features: channels of the fusion path.
        out_channels: channels of the four reassembled levels.
        max_depth, min_depth: output range in metres (DDAD 200, nuScenes 80).
    """

    def __init__(
        self,
        embed_dim: int = 384,
        features: int = 256,
        out_channels: Sequence[int] = (48, 96, 192, 384),
        max_depth: float = 200.0,
        min_depth: float = 0.1,
    ) -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError(f"out_channels must have 4 entries, got {tuple(out_channels)}")
        if not 0.0 <= min_depth < max_depth:
            raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
        self.max_depth = float(max_depth)
        self.min_depth = float(min_depth)
        c0, c1, c2, c3 = out_channels
        self.projects = nn.ModuleList(nn.Conv2d(embed_dim, c, 1) for c in out_channels)
        self.resample = nn.ModuleList(
            [
                nn.ConvTranspose2d(c0, c0, 4, stride=4),
                nn.ConvTranspose2d(c1, c1, 2, stride=2),
                nn.Identity(),
                nn.Conv2d(c3, c3, 3, stride=2, padding=1),
            ]
        )
        self.layer_rn = nn.ModuleList(
            nn.Conv2d(c, features, 3, padding=1, bias=False) for c in out_channels
        )
        self.fusion = nn.ModuleList(_FusionBlock(features, has_skip=k < 3) for k in range(4))
        self.head = nn.ModuleDict(
            {
                "conv1": nn.Conv2d(features, features // 2, 3, padding=1),
                "conv2": nn.Conv2d(features // 2, 32, 3, padding=1),
                "conv3": nn.Conv2d(32, 1, 1),
            }
        )

    def extra_repr(self) -> str:
        return f"min_depth={self.min_depth}, max_depth={self.max_depth}"

    def forward(self, layers: Sequence[torch.Tensor], image_size: tuple[int, int]) -> torch.Tensor:
        """Decode.

        Args:
            layers: four (B', D, Hp, Wp) floating token maps, shallow to deep.
            image_size: (H, W) of the output.

        Returns:
            (B', 1, H, W) depth in [min_depth, max_depth], the layers' dtype.
        """
        if len(layers) != 4:
            raise ValueError(f"layers must hold 4 token maps, got {len(layers)}")
        pyramid = [
            rn(res(proj(x)))
            for x, proj, res, rn in zip(
                layers, self.projects, self.resample, self.layer_rn, strict=True
            )
        ]
        h0, w0 = pyramid[0].shape[-2:]
        path = self.fusion[3](pyramid[3], None, pyramid[2].shape[-2:])
        path = self.fusion[2](path, pyramid[2], pyramid[1].shape[-2:])
        path = self.fusion[1](path, pyramid[1], pyramid[0].shape[-2:])
        path = self.fusion[0](path, pyramid[0], (2 * h0, 2 * w0))
        # DPT upsamples to full resolution after conv1 (features / 2 channels); upsampling
        # after conv2 (32 channels) keeps the full-resolution tensors 4x smaller.
        out = F.relu(self.head["conv2"](self.head["conv1"](path)))
        out = F.interpolate(out, size=tuple(image_size), mode="bilinear", align_corners=True)
        logit = self.head["conv3"](out)
        return self.min_depth + (self.max_depth - self.min_depth) * torch.sigmoid(logit)
