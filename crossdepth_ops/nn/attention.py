"""CrossImageAttention: learned projections around ``windowed_attention``.

A drop-in module for surround-view networks: every token of one camera image attends to the
tokens of the *other* images of its rig snapshot that fall into its cylinder window
(docs/spec.md sections 1-4). Conventions follow ``torch.nn.MultiheadAttention`` and NATTEN's
modules: ``dim``, ``num_heads``, ``qkv_bias``, ``proj_drop``, ``extra_repr``.
"""

from __future__ import annotations

import torch
from torch import nn

from crossdepth_ops.functional import build_grid, windowed_attention
from crossdepth_ops.grid import CylinderGrid, pack_tokens, unpack_tokens

__all__ = ["CrossImageAttention"]


class CrossImageAttention(nn.Module):
    r"""Cross-image windowed attention over per-camera feature maps.

    For features ``x`` (B, N, F, Hp, Wp), tokens are packed in (b, n, i, j) order (the order of
    ``build_grid`` on (B, N, Hp, Wp, 3) point maps), projected to ``q, k, v`` (T, H, F / H),
    attended with ``crossdepth_ops.windowed_attention`` and projected back:

        out = proj_drop(W_o windowed_attention(W_q x, W_k x, W_v x, grid) + b_o)

    Queries that have no candidate (no other image in their window, or an invalid point) get
    0 from the attention, so their output is ``proj.bias``; networks add the module's output
    residually, where that is a constant shift the following layers absorb.

    Args:
        dim: feature channels F; divisible by ``num_heads``.
        num_heads: attention heads H (head dim C = dim / H).
        window: K_W of the grid built from ``points`` (odd, >= 1).
        n_theta, n_h: cylinder bins of the grid built from ``points``.
        qkv_bias: learn biases of the Q/K/V projections.
        proj_drop: dropout probability after the output projection.
        exclude_same_image: the grid's candidate rule when built from ``points``.
        backend: "auto", "cuda", "triton", "warp" or "torch", for building the grid and the
            attention.

    ``window``, ``n_theta``, ``n_h`` and ``exclude_same_image`` only apply when the module
    builds the grid itself; a ``grid`` passed to ``forward`` carries its own settings, so one
    grid serves every layer of a network.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        window: int = 5,
        n_theta: int = 360,
        n_h: int = 128,
        qkv_bias: bool = True,
        proj_drop: float = 0.0,
        exclude_same_image: bool = True,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if dim <= 0 or num_heads <= 0:
            raise ValueError(f"dim and num_heads must be positive, got {dim} and {num_heads}")
        if dim % num_heads != 0:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.window = window
        self.n_theta = n_theta
        self.n_h = n_h
        self.exclude_same_image = exclude_same_image
        self.backend = backend
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(proj_drop)

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, num_heads={self.num_heads}, head_dim={self.head_dim}, "
            f"window={self.window}, n_theta={self.n_theta}, n_h={self.n_h}, "
            f"qkv_bias={self.qkv.bias is not None}, "
            f"exclude_same_image={self.exclude_same_image}, backend={self.backend!r}"
        )

    def forward(
        self,
        x: torch.Tensor,
        grid: CylinderGrid | None = None,
        points: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend across the images of each rig snapshot.

        Args:
            x: (B, N, F, Hp, Wp) floating features, F = ``dim``.
            grid: a CylinderGrid over the T = B * N * Hp * Wp tokens in (b, n, i, j) order.
            points: (B, N, Hp, Wp, 3) ego-frame token points (relative to the rig origin),
                to build the grid from; give exactly one of ``grid`` and ``points``.

        Returns:
            (B, N, F, Hp, Wp) tensor (contiguous) of x's dtype, or of the autocast dtype
            under ``torch.autocast`` (the projections and the attention run in it, see
            ``crossdepth_ops.windowed_attention``).
        """
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise TypeError(f"x must be a floating torch.Tensor, got {getattr(x, 'dtype', x)!r}")
        if x.dim() != 5 or x.shape[2] != self.dim:
            raise ValueError(
                f"x must have shape (B, N, F={self.dim}, Hp, Wp), got {tuple(x.shape)}"
            )
        if (grid is None) == (points is None):
            raise ValueError("give exactly one of grid and points")
        b, n, f, hp, wp = x.shape
        if grid is None:
            if not isinstance(points, torch.Tensor) or tuple(points.shape) != (b, n, hp, wp, 3):
                raise ValueError(
                    f"points must have shape (B, N, Hp, Wp, 3) = {(b, n, hp, wp, 3)}, "
                    f"got {tuple(getattr(points, 'shape', ()))}"
                )
            grid = build_grid(
                points,
                None,
                n_theta=self.n_theta,
                n_h=self.n_h,
                window=self.window,
                exclude_same_image=self.exclude_same_image,
                backend=self.backend,
            )
        elif not isinstance(grid, CylinderGrid):
            raise TypeError(f"grid must be a CylinderGrid, got {type(grid).__name__}")
        t = b * n * hp * wp
        if grid.n_tokens != t:
            raise ValueError(
                f"grid has {grid.n_tokens} tokens but x has B*N*Hp*Wp = {t} "
                f"(x shape {tuple(x.shape)})"
            )
        qkv = self.qkv(pack_tokens(x)).view(t, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.unbind(1)
        out = windowed_attention(q, k, v, grid, backend=self.backend)
        out = self.proj_drop(self.proj(out.reshape(t, f)))
        return unpack_tokens(out, (b, n, hp, wp)).contiguous()
