"""A plain ViT encoder (ViT-S/16 by default) on torch's scaled_dot_product_attention.

Written in the package rather than taken from timm, whose import pulls torchvision. The
parameter names follow timm's ``VisionTransformer`` (and DINO / DINOv2, which use the same
layout), so their state dicts load from a local file: nothing is downloaded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["LoRALinear", "VisionTransformer", "vit_s16", "vit_b16"]


class LoRALinear(nn.Linear):
    r"""``nn.Linear`` with an optional low-rank update (LoRA).

        y = x W^T + b + (alpha / rank) (x A^T) B^T,    A (rank, in), B (out, rank)

    B starts at zero, so the layer starts as the plain linear map (and A's first gradient is
    zero; it moves once B has). The base ``weight``/``bias`` keep nn.Linear's names, so
    state dicts without LoRA load unchanged.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        bias: bool = True,
        rank: int = 0,
        alpha: float | None = None,
    ) -> None:
        super().__init__(in_features, out_features, bias=bias)
        if rank < 0:
            raise ValueError(f"rank must be >= 0, got {rank}")
        self.rank = rank
        self.scaling = (alpha if alpha is not None else rank) / rank if rank else 0.0
        if rank:
            self.lora_a = nn.Parameter(torch.empty(rank, in_features))
            self.lora_b = nn.Parameter(torch.zeros(out_features, rank))
            nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = super().forward(x)
        if self.rank:
            out = out + F.linear(F.linear(x, self.lora_a), self.lora_b) * self.scaling
        return out

    def extra_repr(self) -> str:
        return super().extra_repr() + (f", rank={self.rank}" if self.rank else "")


class _Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qkv_bias: bool, lora_rank: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = LoRALinear(dim, 3 * dim, bias=qkv_bias, rank=lora_rank)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, d = x.shape
        qkv = self.qkv(x).view(b, length, 3, self.num_heads, d // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, length, d))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_values))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        qkv_bias: bool,
        lora_rank: int,
        init_values: float | None,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, num_heads, qkv_bias, lora_rank)
        self.ls1 = _LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = _LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """ViT encoder returning four token layers as feature maps for a DPT decoder.

    Args:
        img_size: image side the position embedding is stored for (224 -> 14 x 14 tokens);
            other sizes interpolate it bicubically at run time.
        patch_size: patch side p in pixels.
        embed_dim, depth, num_heads, mlp_ratio, qkv_bias: the usual ViT sizes.
        num_register_tokens: extra learned tokens after the class token (DINOv2-reg).
        init_values: LayerScale init (DINOv2 uses it); None for none (timm ViT, DINO).
        lora_rank: rank of a LoRA update on every attention qkv projection (0 = none).
        out_indices: the four blocks whose outputs are returned; default evenly spaced,
            (2, 5, 8, 11) for depth 12.

    ``forward(x)`` takes (B, 3, H, W) images with H, W multiples of p (normalised as the
    weights expect) and returns four (B, embed_dim, H/p, W/p) maps: the chosen blocks'
    patch tokens after the final LayerNorm (class and register tokens dropped).
    """

    def __init__(
        self,
        img_size: int = 224,
        patch_size: int = 16,
        embed_dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        num_register_tokens: int = 0,
        init_values: float | None = None,
        lora_rank: int = 0,
        out_indices: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(
                f"embed_dim ({embed_dim}) must be divisible by num_heads ({num_heads})"
            )
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.lora_rank = lora_rank
        if out_indices is None:
            out_indices = [max(0, (k + 1) * depth // 4 - 1) for k in range(4)]
        if len(out_indices) != 4 or not all(0 <= i < depth for i in out_indices):
            raise ValueError(
                f"out_indices must be 4 block indices in [0, {depth}), got {out_indices}"
            )
        self.out_indices = tuple(out_indices)
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.reg_token = (
            nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
            if num_register_tokens
            else None
        )
        grid = img_size // patch_size
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.blocks = nn.ModuleList(
            _Block(embed_dim, num_heads, mlp_ratio, qkv_bias, lora_rank, init_values)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.reg_token is not None:
            nn.init.normal_(self.reg_token, std=1e-6)

    def _pos_embed(self, hp: int, wp: int) -> torch.Tensor:
        """(1, 1 + hp * wp, D) position embedding, the patch part resized to (hp, wp)."""
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        side = math.isqrt(patch_pos.shape[1])
        if (side, side) == (hp, wp):
            return self.pos_embed
        patch_pos = patch_pos.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(
            patch_pos.float(), size=(hp, wp), mode="bicubic", align_corners=False
        ).to(self.pos_embed.dtype)
        return torch.cat([cls_pos, patch_pos.flatten(2).transpose(1, 2)], dim=1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        b, _, h, w = x.shape
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {(h, w)} must be a multiple of patch_size {p}")
        hp, wp = h // p, w // p
        tokens = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self._pos_embed(hp, wp)
        if self.reg_token is not None:
            tokens = torch.cat([tokens[:, :1], self.reg_token.expand(b, -1, -1), tokens[:, 1:]], 1)
        skip = tokens.shape[1] - hp * wp
        feats: dict[int, torch.Tensor] = {}
        for i, block in enumerate(self.blocks[: max(self.out_indices) + 1]):
            tokens = block(tokens)
            if i in self.out_indices:
                feat = self.norm(tokens[:, skip:])
                feats[i] = feat.transpose(1, 2).reshape(b, self.embed_dim, hp, wp)
        return [feats[i] for i in self.out_indices]

    def load_pretrained(self, state: str | os.PathLike | Mapping[str, torch.Tensor]) -> None:
        """Load a timm / DINO / DINOv2-style ViT state dict from a local file or a mapping.

        Checkpoint wrappers ("model", "state_dict", "teacher") and key prefixes ("module.",
        "backbone.", "encoder.") are unwrapped; classifier/head and mask-token keys are
        ignored; DINOv2's ``register_tokens`` load as ``reg_token``; a position embedding of
        another grid size is resized bicubically. Missing or unexpected keys (other than the
        LoRA parameters, which start from their init) raise ``KeyError``.
        """
        if isinstance(state, (str, os.PathLike)):
            state = torch.load(state, map_location="cpu", weights_only=True)
        for wrapper in ("model", "state_dict", "teacher"):
            if wrapper in state and isinstance(state[wrapper], Mapping):
                state = state[wrapper]
        cleaned: dict[str, torch.Tensor] = {}
        for key, value in state.items():
            for prefix in ("module.", "backbone.", "encoder."):
                key = key.removeprefix(prefix)
            if key.startswith(("head", "fc_norm", "mask_token")):
                continue
            cleaned["reg_token" if key == "register_tokens" else key] = value
        pos = cleaned.get("pos_embed")
        if pos is not None and pos.shape != self.pos_embed.shape:
            side = math.isqrt(pos.shape[1] - 1)
            target = math.isqrt(self.pos_embed.shape[1] - 1)
            grid = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
            grid = F.interpolate(grid, size=(target, target), mode="bicubic", align_corners=False)
            cleaned["pos_embed"] = torch.cat(
                [pos[:, :1].float(), grid.flatten(2).transpose(1, 2)], dim=1
            ).to(pos.dtype)
        result = self.load_state_dict(cleaned, strict=False)
        missing = [k for k in result.missing_keys if ".lora_" not in k]
        if missing or result.unexpected_keys:
            raise KeyError(
                f"state dict does not match the ViT: missing {missing}, "
                f"unexpected {result.unexpected_keys}"
            )


def vit_s16(**kwargs: object) -> VisionTransformer:
    """ViT-S/16: embed_dim 384, depth 12, 6 heads (22M parameters)."""
    return VisionTransformer(patch_size=16, embed_dim=384, depth=12, num_heads=6, **kwargs)


def vit_b16(**kwargs: object) -> VisionTransformer:
    """ViT-B/16: embed_dim 768, depth 12, 12 heads (86M parameters)."""
    return VisionTransformer(patch_size=16, embed_dim=768, depth=12, num_heads=12, **kwargs)
