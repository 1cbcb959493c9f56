"""bucket_sort, pure torch (docs/spec.md section 2)."""

from __future__ import annotations

import torch
from torch import Tensor


def bucket_sort(cell: Tensor, n_cells: int) -> tuple[Tensor, Tensor, Tensor]:
    """Stable sort of the tokens by cell, invalid tokens (cell -1) last.

    Args:
        cell: (T,) int64, -1 or in [0, n_cells).
        n_cells: number of cells of the grid.

    Returns:
        order (T,) int64 (sorted position -> token index), offsets (n_cells + 1,) int64
        (tokens of cell c are order[offsets[c]:offsets[c+1]]) and max_occupancy, a 0-dim
        int64 tensor on cell's device.
    """
    key = torch.where(cell >= 0, cell, torch.full_like(cell, n_cells))
    order = torch.sort(key, stable=True).indices
    # scatter_add of integers instead of bincount: no host read, exact on every device.
    counts = torch.zeros(n_cells + 1, dtype=torch.int64, device=cell.device)
    counts.scatter_add_(0, key, torch.ones_like(key))
    counts = counts[:n_cells]
    offsets = torch.zeros(n_cells + 1, dtype=torch.int64, device=cell.device)
    offsets[1:] = torch.cumsum(counts, dim=0)
    max_occupancy = counts.amax()
    return order, offsets, max_occupancy
