"""The window relation of docs/spec.md section 3, as padded candidate blocks in canonical order.

Shared by window_neighbors and both attention passes: the forward walks a query's window,
the backward walks a key's window (the relation is symmetric), with the same code.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor

# Elements of one padded (queries x candidates) block; the gathered (Q, M, H, C) tensors of a
# chunk hold CHUNK_ELEMENTS * H * C values at most when the budget is divided by H * C.
CHUNK_ELEMENTS = 1 << 23


def window_offsets(n_theta: int, window: int) -> tuple[Tensor, Tensor]:
    """Row offsets dv = -r..r and the de-duplicated angular offsets d = -r..min(r, n_theta-r-1).

    Offset d reaches the same cell as d - n_theta; it is that cell's first visit exactly when
    d - n_theta < -r, which keeps each cell once when n_theta <= 2r.
    """
    r = (window - 1) // 2
    dv = torch.arange(-r, r + 1, dtype=torch.int64)
    d = torch.arange(-r, min(r, n_theta - r - 1) + 1, dtype=torch.int64)
    return dv, d


def window_cells(cell: Tensor, n_theta: int, n_h: int, window: int) -> Tensor:
    """Window cells of each token in canonical order (rows ascending, then d ascending).

    Args:
        cell: (Q,) int64 cells, -1 for invalid tokens.

    Returns:
        (Q, n_rows * n_d) int64 cells; -1 for rows past the grid edge and invalid tokens.
    """
    dv, d = window_offsets(n_theta, window)
    dv = dv.to(cell.device)
    d = d.to(cell.device)
    plane = n_h * n_theta
    c = cell.clamp(min=0)
    f = c // plane
    v = (c // n_theta) % n_h
    u = c % n_theta
    rows = v[:, None] + dv[None, :]  # (Q, R)
    cols = torch.remainder(u[:, None] + d[None, :], n_theta)  # (Q, D)
    cells = (f[:, None, None] * n_h + rows[:, :, None]) * n_theta + cols[:, None, :]
    keep = (rows >= 0) & (rows < n_h) & (cell >= 0)[:, None]
    cells = torch.where(keep[:, :, None], cells, torch.full_like(cells, -1))
    return cells.reshape(cell.shape[0], dv.numel() * d.numel())  # explicit: Q may be 0


def window_counts(cells: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
    """Start (sorted position) and token count of every window cell.

    Args:
        cells: (Q, W) int64 window cells (-1 = none); offsets: (n_cells + 1,) int64.

    Returns:
        start (Q, W) and count (Q, W) int64 (count 0 for -1 cells).
    """
    c = cells.clamp(min=0)
    start = offsets[c]
    count = torch.where(cells >= 0, offsets[c + 1] - start, torch.zeros_like(start))
    return start, count


def candidate_block(
    query: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
) -> tuple[Tensor, Tensor]:
    """Padded candidate lists of some tokens, in canonical order.

    Args:
        query: (Q,) int64 token indices; cell, image_id, order: (T,) int64;
        offsets: (n_cells + 1,) int64.

    Returns:
        index (Q, M) int64 candidate token indices (0 where padded) and mask (Q, M) bool
        (True for real candidates). M is the largest window population among the queries.
    """
    cells = window_cells(cell[query], n_theta, n_h, window)
    start, count = window_counts(cells, offsets)
    incl = torch.cumsum(count, dim=1)
    total = incl[:, -1:]
    m_max = int(total.max()) if query.numel() else 0
    m = torch.arange(m_max, device=cell.device).expand(query.shape[0], m_max)
    slot = torch.searchsorted(incl, m.contiguous(), right=True).clamp(max=cells.shape[1] - 1)
    pos = start.gather(1, slot) + m - (incl - count).gather(1, slot)
    inside = m < total
    pos = torch.where(inside, pos, torch.zeros_like(pos))
    index = order[pos] if order.numel() else pos
    mask = inside
    if exclude_same_image:
        mask = mask & (image_id[index] != image_id[query][:, None])
    index = torch.where(mask, index, torch.zeros_like(index))
    return index, mask


def plan_chunks(totals: Tensor, budget: int) -> Iterator[Tensor]:
    """Split the tokens with a non-empty window into chunks of bounded padded size.

    Tokens are taken in ascending order of window population, so a chunk [a, b) is padded
    to the population of its last token; each chunk holds at most ``budget`` padded
    elements (a single token with a larger window forms a chunk of its own).

    Args:
        totals: (T,) int64 window population of each token (0 = nothing to do).
        budget: padded elements allowed per chunk.

    Yields:
        (Q,) int64 token indices on totals' device, in ascending token order per chunk.
    """
    tot = totals.cpu().numpy()
    tokens = np.nonzero(tot > 0)[0]
    if tokens.size == 0:
        return
    tokens = tokens[np.argsort(tot[tokens], kind="stable")]
    sizes = tot[tokens]
    a = 0
    while a < tokens.size:
        width = np.arange(1, tokens.size - a + 1) * sizes[a:]
        b = a + max(1, int(np.searchsorted(width, budget, side="right")))
        yield torch.from_numpy(np.sort(tokens[a:b])).to(totals.device)
        a = b


def window_totals(
    cell: Tensor, offsets: Tensor, n_theta: int, n_h: int, window: int
) -> Tensor:
    """(T,) int64 number of valid tokens in each token's window (before image exclusion)."""
    _, count = window_counts(window_cells(cell, n_theta, n_h, window), offsets)
    return count.sum(dim=1)


def window_chunks(
    cell: Tensor, offsets: Tensor, n_theta: int, n_h: int, window: int, budget: int
) -> Iterator[Tensor]:
    """plan_chunks over the window populations of all tokens (see plan_chunks)."""
    return plan_chunks(window_totals(cell, offsets, n_theta, n_h, window), budget)
