"""CameraRayEmbedding: NeRF-style sinusoidal encoding of each token's viewing ray."""

from __future__ import annotations

import math

import torch
from torch import nn

from crossdepth_ops.geometry import camera_rays

__all__ = ["CameraRayEmbedding"]


class CameraRayEmbedding(nn.Module):
    r"""Encode the unit ray of every token in its own camera frame.

    The ray d = (x, y, z) of token (i, j) passes through pixel ((j + 0.5) p, (i + 0.5) p) of
    its image (``geometry.camera_rays`` on the pixel intrinsics, i.e. the intrinsics scaled
    to the token grid). Its embedding, channel by channel, is

        [d (if include_input), sin(2^0 pi d), cos(2^0 pi d), ..., sin(2^(L-1) pi d),
         cos(2^(L-1) pi d)],    L = num_freqs,

    each entry a block of 3 channels (x, y, z), so ``out_channels`` E = 3 * (2 L + 1) with the
    input and 6 L without (69 for the default L = 11). The module has no parameters.

    Args:
        num_freqs: number of octaves L (>= 0).
        include_input: prepend the ray itself.
    """

    def __init__(self, num_freqs: int = 11, include_input: bool = True) -> None:
        super().__init__()
        if isinstance(num_freqs, bool) or not isinstance(num_freqs, int) or num_freqs < 0:
            raise ValueError(f"num_freqs must be an int >= 0, got {num_freqs!r}")
        if num_freqs == 0 and not include_input:
            raise ValueError("num_freqs=0 with include_input=False gives an empty embedding")
        self.num_freqs = num_freqs
        self.include_input = include_input
        self.out_channels = 3 * (2 * num_freqs + int(include_input))

    def extra_repr(self) -> str:
        return (
            f"num_freqs={self.num_freqs}, include_input={self.include_input}, "
            f"out_channels={self.out_channels}"
        )

    def forward(self, intrinsics: torch.Tensor, Hp: int, Wp: int, patch: int) -> torch.Tensor:
        """Embed the rays of a (Hp, Wp) token grid.

        Args:
            intrinsics: (B, N, 3, 3) floating pixel intrinsics of the full-resolution images.
            Hp, Wp: token grid size; patch: token size in pixels.

        Returns:
            (B, N, E, Hp, Wp) tensor of intrinsics' dtype, E = ``out_channels``.
        """
        if not isinstance(intrinsics, torch.Tensor) or intrinsics.dim() != 4:
            raise ValueError(
                f"intrinsics must have shape (B, N, 3, 3), got "
                f"{tuple(getattr(intrinsics, 'shape', ()))}"
            )
        rays = camera_rays(intrinsics, Hp, Wp, patch)  # (B, N, Hp, Wp, 3)
        parts = [rays] if self.include_input else []
        for k in range(self.num_freqs):
            angle = rays * (math.pi * 2.0**k)
            parts += [torch.sin(angle), torch.cos(angle)]
        return torch.cat(parts, dim=-1).permute(0, 1, 4, 2, 3).contiguous()
