"""Warp window neighbourhood (docs/spec.md section 3): the window walk and the explicit lists.

``window_funcs()`` holds the window geometry that every window kernel shares (these lists and
both attention passes). A row of the window is the run of min(2r + 1, n_theta) cells that
starts at u - r (mod n_theta): cells of d = -r .. min(r, n_theta - r - 1), each cell once when
n_theta <= 2r. In bucket order that run is one range of sorted positions, or two where it
wraps past the end of the row (docs/kernels.md, "Sorted space"). Every kernel walks rows
ascending, then these ranges in d order: the canonical order.

The lists are built by count, scan (torch.cumsum) and fill; reading the total back to size
the index array is this op's one host synchronisation, which docs/spec.md allows here only.
"""

# No ``from __future__ import annotations``: Warp reads the kernels' annotations as objects
# (string annotations of kernels nested in a function cannot see the function's ``wp``).

import functools
from types import SimpleNamespace

import torch

from . import _runtime


@functools.cache
def window_funcs() -> SimpleNamespace:
    """Warp functions of the window geometry of docs/backends.md ("Derived quantities")."""
    wp = _runtime.warp()

    @wp.func
    def window_span(c: wp.int64, n_theta: int, n_h: int, r: int):
        """Cell c's window as (cell index of row 0 of its frame, first row v', last row v',
        first column of segment 0, end column of segment 0, end column of segment 1), the
        divisions done once per token. A row's window cells start at (u - r) mod n_theta and
        run over min(2r + 1, n_theta) cells; segment 0 runs up to the end of the row, segment 1
        (columns 0 .. end1) holds what wraps past it and is empty when end1 is 0."""
        plane = wp.int64(n_h) * wp.int64(n_theta)
        f = c // plane
        in_plane = c - f * plane
        v = int(in_plane // wp.int64(n_theta))
        start = int(in_plane) - v * n_theta - r
        if start < 0:
            start = (start % n_theta + n_theta) % n_theta
        stop = start + wp.min(2 * r + 1, n_theta)
        return (
            f * plane,
            wp.max(v - r, 0),
            wp.min(v + r, n_h - 1),
            start,
            wp.min(stop, n_theta),
            wp.max(stop - n_theta, 0),
        )

    @wp.func
    def segment_bounds(
        offsets: wp.array(dtype=wp.int64),
        frame_base: wp.int64,
        row: int,
        n_theta: int,
        segment: int,
        start: int,
        end0: int,
        end1: int,
    ):
        """Sorted positions [begin, end) of segment 0 or 1 of a window row (see window_span), in
        canonical (d ascending) order: a segment's cells are consecutive, so are its tokens."""
        row_base = frame_base + wp.int64(row) * wp.int64(n_theta)
        if segment == 0:
            return int(offsets[row_base + wp.int64(start)]), int(offsets[row_base + wp.int64(end0)])
        return int(offsets[row_base]), int(offsets[row_base + wp.int64(end1)])

    @wp.func
    def is_candidate(t: int, s: int, image_id: wp.array(dtype=wp.int64), exclude_same_image: bool):
        """Whether window token s is a candidate of t (the same-image rule)."""
        return not exclude_same_image or image_id[s] != image_id[t]

    return SimpleNamespace(
        window_span=window_span, segment_bounds=segment_bounds, is_candidate=is_candidate
    )


@functools.cache
def _kernels() -> SimpleNamespace:
    """Compile-on-first-launch kernels (integer only: one instance each)."""
    wp = _runtime.warp()
    funcs = window_funcs()
    window_span, segment_bounds, is_candidate = (
        funcs.window_span,
        funcs.segment_bounds,
        funcs.is_candidate,
    )

    @wp.kernel(enable_backward=False)
    def count_candidates(
        cell: wp.array(dtype=wp.int64),
        image_id: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
        offsets: wp.array(dtype=wp.int64),
        n_theta: int,
        n_h: int,
        r: int,
        exclude_same_image: bool,
        count: wp.array(dtype=wp.int64),
    ):
        """count[t] = |S(t)| (0 for an invalid token)."""
        t = wp.tid()
        c = cell[t]
        n = wp.int64(0)
        if c >= wp.int64(0):
            frame_base, row_first, row_last, start, end0, end1 = window_span(c, n_theta, n_h, r)
            for row in range(row_first, row_last + 1):
                for segment in range(2):
                    begin, end = segment_bounds(
                        offsets, frame_base, row, n_theta, segment, start, end0, end1
                    )
                    for p in range(begin, end):
                        if is_candidate(t, int(order[p]), image_id, exclude_same_image):
                            n += wp.int64(1)
        count[t] = n

    @wp.kernel(enable_backward=False)
    def fill_candidates(
        cell: wp.array(dtype=wp.int64),
        image_id: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
        offsets: wp.array(dtype=wp.int64),
        n_theta: int,
        n_h: int,
        r: int,
        exclude_same_image: bool,
        nbr_offsets: wp.array(dtype=wp.int64),
        nbr_index: wp.array(dtype=wp.int64),
    ):
        """nbr_index[nbr_offsets[t] : nbr_offsets[t + 1]] = S(t) in canonical order."""
        t = wp.tid()
        c = cell[t]
        if c < wp.int64(0):
            return
        at = nbr_offsets[t]
        frame_base, row_first, row_last, start, end0, end1 = window_span(c, n_theta, n_h, r)
        for row in range(row_first, row_last + 1):
            for segment in range(2):
                begin, end = segment_bounds(
                    offsets, frame_base, row, n_theta, segment, start, end0, end1
                )
                for p in range(begin, end):
                    s = order[p]
                    if is_candidate(t, int(s), image_id, exclude_same_image):
                        nbr_index[at] = s
                        at += wp.int64(1)

    return SimpleNamespace(count_candidates=count_candidates, fill_candidates=fill_candidates)


def window_neighbors(
    cell: torch.Tensor,
    image_id: torch.Tensor,
    order: torch.Tensor,
    offsets: torch.Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Explicit candidate lists in CSR form (docs/backends.md ``window_neighbors``).

    Args:
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64 from bucket_sort.
        n_theta, n_h, window, exclude_same_image: the grid's window rule.

    Returns:
        nbr_offsets (T + 1,) int64 and nbr_index (nnz,) int64 token indices, canonical order.
    """
    kernels = _kernels()
    device = cell.device
    n_tokens = cell.shape[0]
    r = (window - 1) // 2
    count = torch.empty(n_tokens, dtype=torch.int64, device=device)
    _runtime.launch(
        kernels.count_candidates,
        n_tokens,
        [cell, image_id, order, offsets, n_theta, n_h, r, exclude_same_image, count],
        device,
    )
    nbr_offsets = torch.zeros(n_tokens + 1, dtype=torch.int64, device=device)
    torch.cumsum(count, dim=0, out=nbr_offsets[1:])
    nbr_index = torch.empty(int(nbr_offsets[-1]), dtype=torch.int64, device=device)
    _runtime.launch(
        kernels.fill_candidates,
        n_tokens,
        [
            cell,
            image_id,
            order,
            offsets,
            n_theta,
            n_h,
            r,
            exclude_same_image,
            nbr_offsets,
            nbr_index,
        ],
        device,
    )
    return nbr_offsets, nbr_index
