"""window_neighbors, pure torch: explicit CSR candidate lists (docs/spec.md section 3)."""

from __future__ import annotations

import torch
from torch import Tensor

from .window import CHUNK_ELEMENTS, candidate_block, window_chunks


def window_neighbors(
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
) -> tuple[Tensor, Tensor]:
    """Candidate lists of every token in canonical order.

    Args:
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.

    Returns:
        nbr_offsets (T + 1,) int64 and nbr_index (nnz,) int64: the candidates of token t are
        nbr_index[nbr_offsets[t]:nbr_offsets[t + 1]].
    """
    n_tokens = cell.shape[0]
    counts = torch.zeros(n_tokens, dtype=torch.int64, device=cell.device)
    blocks = []
    for query in window_chunks(cell, offsets, n_theta, n_h, window, CHUNK_ELEMENTS):
        index, mask = candidate_block(
            query, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
        )
        counts[query] = mask.sum(dim=1)
        blocks.append((query, index, mask))
    nbr_offsets = torch.zeros(n_tokens + 1, dtype=torch.int64, device=cell.device)
    nbr_offsets[1:] = torch.cumsum(counts, dim=0)
    nbr_index = torch.empty(int(nbr_offsets[-1]), dtype=torch.int64, device=cell.device)
    for query, index, mask in blocks:
        rank = torch.cumsum(mask.to(torch.int64), dim=1) - 1
        dest = nbr_offsets[query][:, None] + rank
        nbr_index[dest[mask]] = index[mask]
    return nbr_offsets, nbr_index
