"""CAMFusion: fuse camera-ray embeddings into per-camera feature maps."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["CAMFusion"]


class CAMFusion(nn.Module):
    """Concatenate features and ray embeddings, 3x3 convolution back to ``dim`` channels.

        out = Conv3x3([x ; cast(emb, x.dtype)])   (padding 1, per image)

    Args:
        dim: feature channels F (input and output).
        embed_dim: embedding channels E (e.g. ``CameraRayEmbedding.out_channels``).
    """

    def __init__(self, dim: int, embed_dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.embed_dim = embed_dim
        self.conv = nn.Conv2d(dim + embed_dim, dim, kernel_size=3, padding=1)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, embed_dim={self.embed_dim}"

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """Fuse.

        Args:
            x: (B, N, F, Hp, Wp) floating features.
            emb: (B, N, E, Hp, Wp) floating embeddings (any floating dtype; cast to x's).

        Returns:
            (B, N, F, Hp, Wp) tensor of x's dtype (the convolution's under autocast).
        """
        if x.dim() != 5 or x.shape[2] != self.dim:
            raise ValueError(
                f"x must have shape (B, N, F={self.dim}, Hp, Wp), got {tuple(x.shape)}"
            )
        b, n, _, hp, wp = x.shape
        if tuple(emb.shape) != (b, n, self.embed_dim, hp, wp):
            raise ValueError(
                f"emb must have shape (B, N, E, Hp, Wp) = {(b, n, self.embed_dim, hp, wp)}, "
                f"got {tuple(emb.shape)}"
            )
        fused = torch.cat([x, emb.to(x.dtype)], dim=2).flatten(0, 1)
        return self.conv(fused).unflatten(0, (b, n))
