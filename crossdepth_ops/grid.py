"""CylinderGrid: the binned, bucket-sorted tokens of a frame batch, built once and reused.

Every layer and head that attends over the same frame batch reuses one grid: the grid
holds the cells and the bucket order, never anything of q, k or v.

A CylinderGrid is a registered pytree node (``torch.export.register_dataclass``), so it
can be an input or output of ``torch.export``'ed and ``torch.compile``'d functions, and a
safe global for ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor


class GridArgs(NamedTuple):
    """The grid part of every window kernel's arguments (docs/backends.md), in order:
    ``fn(q, k, v, *grid.args, scale)``.

    Attributes:
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.
        n_theta, n_h, window: grid columns and rows, window width K_W.
        exclude_same_image: candidates from other images only.
    """

    cell: Tensor
    image_id: Tensor
    order: Tensor
    offsets: Tensor
    n_theta: int
    n_h: int
    window: int
    exclude_same_image: bool


@dataclass(frozen=True)
class CylinderGrid:
    """Tokens binned on the cylinder and sorted by cell.

    Attributes:
        cell: (T,) int64, (f * n_h + v) * n_theta + u, -1 for invalid tokens.
        image_id: (T,) int64 camera index of each token.
        frame_id: (T,) int64 frame (batch element) of each token.
        order: (T,) int64 sorted position -> token index (valid by (cell, index), then invalid).
        offsets: (n_cells + 1,) int64 CSR offsets of the cells into ``order``.
        max_occupancy: () int64 device tensor, the largest cell population (K_max).
        h_range: (n_frames, 2) float, the (h_min, h_max) used per frame.
        n_theta, n_h, window, n_frames: grid size and window width K_W.
        exclude_same_image: whether same-image tokens are excluded from the candidates.
    """

    cell: Tensor
    image_id: Tensor
    frame_id: Tensor
    order: Tensor
    offsets: Tensor
    max_occupancy: Tensor
    h_range: Tensor
    n_theta: int
    n_h: int
    window: int
    n_frames: int
    exclude_same_image: bool

    @property
    def n_tokens(self) -> int:
        return self.cell.shape[0]

    @property
    def n_cells(self) -> int:
        return self.n_frames * self.n_h * self.n_theta

    @property
    def valid(self) -> Tensor:
        """(T,) bool: tokens with a cell."""
        return self.cell >= 0

    @property
    def device(self) -> torch.device:
        return self.cell.device

    @property
    def args(self) -> GridArgs:
        """The kernels' grid arguments (see :class:`GridArgs`)."""
        return GridArgs(
            self.cell, self.image_id, self.order, self.offsets,
            self.n_theta, self.n_h, self.window, self.exclude_same_image,
        )

    def to(self, device: torch.device | str, non_blocking: bool = False) -> CylinderGrid:
        """The same grid with every tensor on ``device`` (self when already there)."""
        device = torch.device(device)
        if self.cell.device == device:
            return self
        moved = {
            f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), Tensor)
        }
        return dataclasses.replace(self, **moved)

    def __repr__(self) -> str:
        return (
            f"CylinderGrid(T={self.n_tokens}, n_frames={self.n_frames}, n_h={self.n_h}, "
            f"n_theta={self.n_theta}, window={self.window}, "
            f"exclude_same_image={self.exclude_same_image}, device={self.device})"
        )


torch.export.register_dataclass(CylinderGrid, serialized_type_name="crossdepth_ops.CylinderGrid")
torch.serialization.add_safe_globals([CylinderGrid])


def pack_point_maps(points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(B, N, Hp, Wp, 3) point maps -> packed tokens in (b, n, i, j) order.

    Returns:
        points (T, 3), image_id (T,) int64 = n, frame_id (T,) int64 = b, T = B*N*Hp*Wp.
    """
    b, n, hp, wp, _ = points.shape
    per_image = hp * wp
    idx = torch.arange(b * n * per_image, device=points.device)
    image_id = (idx // per_image) % n
    frame_id = idx // (n * per_image)
    return points.reshape(-1, 3), image_id, frame_id


def pack_tokens(x: Tensor) -> Tensor:
    """(B, N, F, Hp, Wp) feature maps -> (T, F) tokens in (b, n, i, j) order."""
    return x.permute(0, 1, 3, 4, 2).reshape(-1, x.shape[2])


def unpack_tokens(x: Tensor, shape: tuple[int, int, int, int]) -> Tensor:
    """(T, F) tokens -> (B, N, F, Hp, Wp) for shape = (B, N, Hp, Wp)."""
    b, n, hp, wp = shape
    return x.reshape(b, n, hp, wp, -1).permute(0, 1, 4, 2, 3)
