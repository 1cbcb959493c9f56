"""Warp windowed attention (docs/spec.md section 4): fused forward and atomic-free backward.

One thread per (token, group of heads) walks the token's window through offsets/order (the
canonical order, see window_neighbors.window_funcs); no candidate list or score matrix is ever
materialised. On the CPU a group is all H heads, so a token's window is walked once; on CUDA
it is one head, for parallelism. The head dim C is a runtime value: the per-thread output
accumulator lives in the output row itself (out[t, h, :], dq/dk/dv[t, h, :] in the backward),
so any C works without a compile-time maximum. Arithmetic is in the input dtype (float32 or
float64), the accumulation dtype of docs/spec.md for both.

On the CPU, C in SPECIALISED_HEAD_DIMS takes kernels compiled for that C
(``windowed_attention_rows``: rows as fixed-size Warp matrices, SIMD row arithmetic, launched
over torch's CPU threads); other C, and CUDA, run the generic kernels below.

Backward (docs/kernels.md): D_t = <dO_t, O_t> first (on the CPU in the same parallel region as the
next kernel, a team barrier between them), then one kernel per (token x, head group) walks x's
window once and, for every candidate y, adds the query-side term of x (y as key) to dQ_x and
the key-side terms of x (y as query, P_yx = exp(scale <q_y, k_x> - lse_y)) to dK_x and dV_x.
S is symmetric, so this covers every pair, each output row has one writer, there are no
atomics, and the summation order is fixed: results are bit-identical run to run.
"""

# No ``from __future__ import annotations``: Warp reads the kernels' annotations as objects
# (string annotations of kernels nested in a function cannot see the function's ``wp``).

import functools
from types import SimpleNamespace
from typing import Any

import torch

from . import _runtime
from .window_neighbors import window_funcs
from .windowed_attention_rows import (
    PRELOADED_HEAD_DIMS,
    SPECIALISED_HEAD_DIMS,
    row_kernels,
    rows_bwd,
    rows_fwd,
)

SUPPORTED_DTYPES = (torch.float32, torch.float64)


@functools.cache
def _kernels() -> SimpleNamespace:
    """Compile-on-first-launch kernels, one float32 and one float64 overload of each."""
    wp = _runtime.warp()
    funcs = window_funcs()
    window_span, segment_bounds, is_candidate = (
        funcs.window_span,
        funcs.segment_bounds,
        funcs.is_candidate,
    )

    @wp.func
    def dot(a: wp.array3d(dtype=Any), i: int, b: wp.array3d(dtype=Any), j: int, h: int):
        """<a[i, h, :], b[j, h, :]>, in four interleaved partial sums (independent add chains)."""
        n = a.shape[2]
        n4 = n - n % 4
        first = a[i, h, 0]
        # four separate constructions: names assigned from one variable would alias it in Warp
        s0 = type(first)(0.0)
        s1 = type(first)(0.0)
        s2 = type(first)(0.0)
        s3 = type(first)(0.0)
        for c in range(0, n4, 4):
            s0 += a[i, h, c] * b[j, h, c]
            s1 += a[i, h, c + 1] * b[j, h, c + 1]
            s2 += a[i, h, c + 2] * b[j, h, c + 2]
            s3 += a[i, h, c + 3] * b[j, h, c + 3]
        for c in range(n4, n):
            s0 += a[i, h, c] * b[j, h, c]
        return (s0 + s1) + (s2 + s3)

    @wp.func
    def fill_row(a: wp.array3d(dtype=Any), i: int, h: int, value: Any):
        """a[i, h, :] = value (the rows start as uninitialised torch.empty memory)."""
        for c in range(a.shape[2]):
            a[i, h, c] = value

    @wp.func
    def scale_row(a: wp.array3d(dtype=Any), i: int, h: int, factor: Any):
        """a[i, h, :] *= factor."""
        for c in range(a.shape[2]):
            a[i, h, c] *= factor

    @wp.func
    def add_row(
        a: wp.array3d(dtype=Any), i: int, h: int, weight: Any, b: wp.array3d(dtype=Any), j: int
    ):
        """a[i, h, :] += weight * b[j, h, :]."""
        for c in range(a.shape[2]):
            a[i, h, c] += weight * b[j, h, c]

    @wp.kernel(enable_backward=False)
    def attention_fwd(
        q: wp.array3d(dtype=Any),
        k: wp.array3d(dtype=Any),
        v: wp.array3d(dtype=Any),
        cell: wp.array(dtype=wp.int64),
        image_id: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
        offsets: wp.array(dtype=wp.int64),
        n_theta: int,
        n_h: int,
        r: int,
        exclude_same_image: bool,
        scale: Any,
        heads_per_thread: int,
        out: wp.array3d(dtype=Any),
        lse: wp.array2d(dtype=Any),
        total: wp.array2d(dtype=Any),
    ):
        """Online softmax over S(t) for heads [g * heads_per_thread, (g + 1) * heads_per_thread).

        While walking, lse[t, h] holds the running maximum and total[t, h] the sum of
        exp(s - running maximum); out[t, h] accumulates the weighted values.
        """
        t, group = wp.tid()
        h_first = group * heads_per_thread
        h_end = h_first + heads_per_thread
        zero = type(scale)(0.0)
        for h in range(h_first, h_end):
            fill_row(out, t, h, zero)
            lse[t, h] = type(scale)(-wp.inf)
            total[t, h] = zero
        cell_t = cell[t]
        if cell_t >= wp.int64(0):
            frame_base, row_first, row_last, start, end0, end1 = window_span(
                cell_t, n_theta, n_h, r
            )
            for row in range(row_first, row_last + 1):
                for segment in range(2):
                    begin, end = segment_bounds(
                        offsets, frame_base, row, n_theta, segment, start, end0, end1
                    )
                    for p in range(begin, end):
                        j = int(order[p])
                        if is_candidate(t, j, image_id, exclude_same_image):
                            for h in range(h_first, h_end):
                                s = scale * dot(q, t, k, j, h)
                                running_max = lse[t, h]
                                if s > running_max:
                                    # the maximum moved: rescale (exp(-inf) = 0 at the first one)
                                    correction = wp.exp(running_max - s)
                                    total[t, h] *= correction
                                    scale_row(out, t, h, correction)
                                    lse[t, h] = s
                                    running_max = s
                                weight = wp.exp(s - running_max)
                                total[t, h] += weight
                                add_row(out, t, h, weight, v, j)
        for h in range(h_first, h_end):
            if total[t, h] > zero:
                scale_row(out, t, h, type(scale)(1.0) / total[t, h])
                lse[t, h] += wp.log(total[t, h])

    @wp.kernel(enable_backward=False)
    def attention_delta(
        grad_out: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any), delta: wp.array2d(dtype=Any)
    ):
        """delta[t, h] = <dO[t, h], O[t, h]>."""
        t, h = wp.tid()
        delta[t, h] = dot(grad_out, t, out, t, h)

    @wp.kernel(enable_backward=False)
    def attention_bwd(
        grad_out: wp.array3d(dtype=Any),
        q: wp.array3d(dtype=Any),
        k: wp.array3d(dtype=Any),
        v: wp.array3d(dtype=Any),
        lse: wp.array2d(dtype=Any),
        delta: wp.array2d(dtype=Any),
        cell: wp.array(dtype=wp.int64),
        image_id: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
        offsets: wp.array(dtype=wp.int64),
        n_theta: int,
        n_h: int,
        r: int,
        exclude_same_image: bool,
        scale: Any,
        heads_per_thread: int,
        dq: wp.array3d(dtype=Any),
        dk: wp.array3d(dtype=Any),
        dv: wp.array3d(dtype=Any),
    ):
        """dq[x, h] over x's candidates as keys; dk[x, h], dv[x, h] over them as queries."""
        x, group = wp.tid()
        h_first = group * heads_per_thread
        h_end = h_first + heads_per_thread
        zero = type(scale)(0.0)
        for h in range(h_first, h_end):
            fill_row(dq, x, h, zero)
            fill_row(dk, x, h, zero)
            fill_row(dv, x, h, zero)
        cell_x = cell[x]
        if cell_x < wp.int64(0):
            return
        frame_base, row_first, row_last, start, end0, end1 = window_span(cell_x, n_theta, n_h, r)
        for row in range(row_first, row_last + 1):
            for segment in range(2):
                begin, end = segment_bounds(
                    offsets, frame_base, row, n_theta, segment, start, end0, end1
                )
                for p in range(begin, end):
                    y = int(order[p])
                    if is_candidate(x, y, image_id, exclude_same_image):
                        for h in range(h_first, h_end):
                            # x as the query, y as its key
                            p_xy = wp.exp(scale * dot(q, x, k, y, h) - lse[x, h])
                            ds_xy = scale * p_xy * (dot(grad_out, x, v, y, h) - delta[x, h])
                            add_row(dq, x, h, ds_xy, k, y)
                            # y as the query, x as its key
                            p_yx = wp.exp(scale * dot(q, y, k, x, h) - lse[y, h])
                            ds_yx = scale * p_yx * (dot(grad_out, y, v, x, h) - delta[y, h])
                            add_row(dk, x, h, ds_yx, q, y)
                            add_row(dv, x, h, p_yx, grad_out, y)

    kernels = SimpleNamespace(attention_fwd={}, attention_delta={}, attention_bwd={})
    # the main module's specialised kernels: defined before its first load, so it loads once
    for head_dim in PRELOADED_HEAD_DIMS:
        row_kernels(head_dim)
    for torch_dtype, real in _runtime.float_types(wp).items():
        rows, vectors = wp.array3d(dtype=real), wp.array2d(dtype=real)
        kernels.attention_fwd[torch_dtype] = wp.overload(
            attention_fwd,
            {
                "q": rows,
                "k": rows,
                "v": rows,
                "scale": real,
                "out": rows,
                "lse": vectors,
                "total": vectors,
            },
        )
        kernels.attention_delta[torch_dtype] = wp.overload(
            attention_delta, {"grad_out": rows, "out": rows, "delta": vectors}
        )
        kernels.attention_bwd[torch_dtype] = wp.overload(
            attention_bwd,
            {
                "grad_out": rows,
                "q": rows,
                "k": rows,
                "v": rows,
                "lse": vectors,
                "delta": vectors,
                "scale": real,
                "dq": rows,
                "dk": rows,
                "dv": rows,
            },
        )
    return kernels


def _heads_per_thread(device: torch.device, n_heads: int) -> int:
    """All heads in one thread on the CPU (one window walk per token), one head per CUDA thread."""
    return 1 if device.type == "cuda" else n_heads


def _specialised(q: torch.Tensor) -> SimpleNamespace | None:
    """The specialised kernels for q's head dim on the CPU, or None (generic kernels)."""
    n_heads, head_dim = q.shape[1:]
    if q.device.type != "cpu" or head_dim not in SPECIALISED_HEAD_DIMS or n_heads == 0:
        return None
    if head_dim in PRELOADED_HEAD_DIMS:
        _kernels()  # completes the main module before its first load (see _kernels)
    return row_kernels(head_dim)


def _check_dtype(q: torch.Tensor) -> None:
    if q.dtype not in SUPPORTED_DTYPES:
        raise TypeError(
            f"q, k, v: the warp backend supports float32 and float64, got {q.dtype} "
            "(use backend='cuda' or 'torch' for float16/bfloat16)"
        )


def windowed_attention_fwd(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    cell: torch.Tensor,
    image_id: torch.Tensor,
    order: torch.Tensor,
    offsets: torch.Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fused windowed attention forward (docs/backends.md ``windowed_attention_fwd``).

    Args:
        q, k, v: (T, H, C) float32 | float64, one dtype.
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.
        n_theta, n_h, window, exclude_same_image: the grid's window rule; scale multiplies <q, k>.

    Returns:
        out (T, H, C) q.dtype and lse (T, H) q.dtype (float32 or float64);
        0 and -inf for an invalid query or an empty candidate set.

    Raises:
        TypeError: for float16/bfloat16 inputs.
    """
    _check_dtype(q)
    n_tokens, n_heads, head_dim = q.shape
    device = q.device
    rows = _specialised(q)
    if rows is not None:
        return rows_fwd(
            rows, q, k, v, cell, image_id, order, offsets,
            n_theta, n_h, window, exclude_same_image, scale,
        )  # fmt: skip
    heads_per_thread = _heads_per_thread(device, n_heads)
    out = torch.empty((n_tokens, n_heads, head_dim), dtype=q.dtype, device=device)
    lse = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    total = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    _runtime.launch(
        _kernels().attention_fwd[q.dtype],
        (n_tokens, n_heads // heads_per_thread),
        [
            q,
            k,
            v,
            cell,
            image_id,
            order,
            offsets,
            n_theta,
            n_h,
            (window - 1) // 2,
            exclude_same_image,
            scale,
            heads_per_thread,
            out,
            lse,
            total,
        ],
        device,
    )
    return out, lse


def windowed_attention_bwd(
    grad_out: torch.Tensor,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    out: torch.Tensor,
    lse: torch.Tensor,
    cell: torch.Tensor,
    image_id: torch.Tensor,
    order: torch.Tensor,
    offsets: torch.Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of the forward (docs/backends.md ``windowed_attention_bwd``).

    Args:
        grad_out, q, k, v, out: (T, H, C) float32 | float64, one dtype; lse: (T, H) as returned
            by windowed_attention_fwd.
        cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image, scale: as for
            the forward.

    Returns:
        dq, dk, dv (T, H, C) q.dtype; zero for tokens without candidates.

    Raises:
        TypeError: for float16/bfloat16 inputs.
    """
    _check_dtype(q)
    device = q.device
    n_tokens, n_heads, head_dim = q.shape
    rows = _specialised(q)
    if rows is not None:
        return rows_bwd(
            rows, grad_out, q, k, v, out, lse, cell, image_id, order, offsets,
            n_theta, n_h, window, exclude_same_image, scale,
        )  # fmt: skip
    kernels = _kernels()
    delta = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    _runtime.launch(
        kernels.attention_delta[q.dtype], (n_tokens, n_heads), [grad_out, out, delta], device
    )
    heads_per_thread = _heads_per_thread(device, n_heads)
    dq = torch.empty((n_tokens, n_heads, head_dim), dtype=q.dtype, device=device)
    dk = torch.empty_like(dq)
    dv = torch.empty_like(dq)
    _runtime.launch(
        kernels.attention_bwd[q.dtype],
        (n_tokens, n_heads // heads_per_thread),
        [
            grad_out,
            q,
            k,
            v,
            lse,
            delta,
            cell,
            image_id,
            order,
            offsets,
            n_theta,
            n_h,
            (window - 1) // 2,
            exclude_same_image,
            scale,
            heads_per_thread,
            dq,
            dk,
            dv,
        ],
        device,
    )
    return dq, dk, dv
