"""Warp cell-bucket sort (docs/spec.md section 2): stable sort by cell, offsets, max occupancy.

``wp.utils.radix_sort_pairs`` is an LSD radix sort, hence stable: sorting (key = cell, or
n_cells for an invalid token; value = token index) from token order gives docs/spec.md's
(cell, token index) order with the invalid tokens last, by token index. Only the bits that
n_cells needs are sorted. Offsets come from one pass over the sorted keys: each position where
the key changes writes the offsets of the cells from the previous key up to its own.

On the CPU a counting sort replaces all of that (``_counting_sort_cpu``): torch's bincount and
cumsum give the offsets, one Warp thread scatters the tokens in token order. Same outputs, bit
for bit; about 4x faster on the paper rig.
"""

# No ``from __future__ import annotations``: Warp reads the kernels' annotations as objects
# (string annotations of kernels nested in a function cannot see the function's ``wp``).

import functools
from types import SimpleNamespace

import torch

from . import _runtime


@functools.cache
def _kernels() -> SimpleNamespace:
    """Compile-on-first-launch kernels (integer only: one instance each)."""
    wp = _runtime.warp()

    @wp.kernel(enable_backward=False)
    def sort_keys(
        cell: wp.array(dtype=wp.int64),
        n_cells: wp.int64,
        keys: wp.array(dtype=wp.int64),
        values: wp.array(dtype=wp.int64),
    ):
        """keys[t] = cell, or n_cells if invalid; values[t] = t (first half of the buffers)."""
        t = wp.tid()
        c = cell[t]
        if c < wp.int64(0):
            c = n_cells
        keys[t] = c
        values[t] = wp.int64(t)

    @wp.kernel(enable_backward=False)
    def key_offsets(
        keys: wp.array(dtype=wp.int64),
        n_tokens: int,
        n_cells: wp.int64,
        offsets: wp.array(dtype=wp.int64),
    ):
        """Thread i in [0, T]: offsets[c] = i for every cell c in (keys[i-1], keys[i]].

        keys[-1] reads as -1 and keys[T] as n_cells, so every offset in [0, n_cells] has
        exactly one writer and offsets[n_cells] is the first invalid position.
        """
        i = wp.tid()
        previous = wp.int64(-1)
        if i > 0:
            previous = keys[i - 1]
        current = n_cells
        if i < n_tokens:
            current = keys[i]
        for c in range(
            int(previous) + 1, int(current) + 1
        ):  # warp ranges are int32: n_cells < 2**31
            offsets[c] = wp.int64(i)

    @wp.kernel(enable_backward=False)
    def max_occupancy(
        keys: wp.array(dtype=wp.int64),
        n_tokens: int,
        n_cells: wp.int64,
        offsets: wp.array(dtype=wp.int64),
        result: wp.array(dtype=wp.int64),
    ):
        """result[0] = max over cells of their token count, from the last position of each run."""
        i = wp.tid()
        c = keys[i]
        if c < n_cells and (i == n_tokens - 1 or keys[i + 1] != c):
            wp.atomic_max(result, 0, wp.int64(i + 1) - offsets[c])

    @wp.kernel(enable_backward=False)
    def scatter_by_key(
        keys: wp.array(dtype=wp.int64),
        n_tokens: int,
        ends: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
    ):
        """One thread, tokens in reverse order: order[--ends[key]] = t. ``ends`` starts as the
        inclusive prefix sum of the key counts (each bucket's end) and ends as each bucket's
        start, i.e. the offsets; filling every bucket from its end, last token first, keeps
        the tokens of a bucket in token order (a stable counting sort)."""
        for i in range(n_tokens):
            t = n_tokens - 1 - i
            k = keys[t]
            p = ends[k] - wp.int64(1)
            order[p] = wp.int64(t)
            ends[k] = p

    return SimpleNamespace(
        sort_keys=sort_keys,
        key_offsets=key_offsets,
        max_occupancy=max_occupancy,
        scatter_by_key=scatter_by_key,
    )


def _counting_sort_cpu(
    cell: torch.Tensor, n_cells: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The CPU path: a counting sort. The histogram, its maximum and its prefix sum are torch's
    (vectorised), the scatter is one Warp thread (``scatter_by_key``), which turns the prefix
    sum into the offsets in place. On the paper rig (46,080 cells) the radix sort path's
    offset kernel alone took about 120 us: its per-cell stores are scalar."""
    n_tokens = cell.shape[0]
    keys = torch.where(cell < 0, n_cells, cell)  # invalid tokens last
    offsets = torch.bincount(keys, minlength=n_cells + 1)
    occupancy = offsets[:n_cells].max()
    offsets.cumsum_(0)
    order = torch.empty(n_tokens, dtype=torch.int64)
    _runtime.launch(_kernels().scatter_by_key, 1, [keys, n_tokens, offsets, order], cell.device)
    return order, offsets, occupancy


def bucket_sort(
    cell: torch.Tensor, n_cells: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stable sort of the tokens by cell (docs/backends.md ``bucket_sort``).

    Args:
        cell: (T,) int64, -1 (invalid) or in [0, n_cells).
        n_cells: number of cells of the grid.

    Returns:
        order (T,) int64 (sorted position -> token index; a view of the first half of the sort's
        double buffer), offsets (n_cells + 1,) int64 and max_occupancy () int64 on cell's device.
    """
    if cell.device.type == "cpu":
        return _counting_sort_cpu(cell, n_cells)
    wp = _runtime.warp()
    kernels = _kernels()
    device = cell.device
    n_tokens = cell.shape[0]
    # radix_sort_pairs ping-pongs between the two halves and leaves the result in the first.
    keys = torch.empty(2 * n_tokens, dtype=torch.int64, device=device)
    values = torch.empty(2 * n_tokens, dtype=torch.int64, device=device)
    _runtime.launch(kernels.sort_keys, n_tokens, [cell, n_cells, keys, values], device)
    with _runtime.torch_stream(device):
        wp.utils.radix_sort_pairs(
            wp.from_torch(keys, requires_grad=False),
            wp.from_torch(values, requires_grad=False),
            n_tokens,
            begin_bit=0,
            end_bit=n_cells.bit_length(),  # keys lie in [0, n_cells]
        )
    offsets = torch.empty(n_cells + 1, dtype=torch.int64, device=device)
    _runtime.launch(kernels.key_offsets, n_tokens + 1, [keys, n_tokens, n_cells, offsets], device)
    occupancy = torch.zeros(1, dtype=torch.int64, device=device)
    _runtime.launch(
        kernels.max_occupancy, n_tokens, [keys, n_tokens, n_cells, offsets, occupancy], device
    )
    return values[:n_tokens], offsets, occupancy.view(())
