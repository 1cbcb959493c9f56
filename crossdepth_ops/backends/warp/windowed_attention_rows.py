"""Warp windowed attention on the CPU for the head dims it is specialised for: the row kernels.

For C in SPECIALISED_HEAD_DIMS the CPU runs kernels compiled for that C (``row_kernels``):
rows as fixed-size Warp matrices, SIMD row arithmetic, launched over interleaved chunks of
PART_CHUNK tokens on torch's CPU threads (``_runtime.launch_parallel``). Same algorithm, same
window walk and same one-writer backward as the generic kernels of ``windowed_attention``
(whose docstring describes them); every other C, and CUDA, runs those.
"""

# No ``from __future__ import annotations``: Warp reads the kernels' annotations as objects
# (string annotations of kernels nested in a function cannot see the function's ``wp``).

import functools
from types import SimpleNamespace
from typing import Any

import torch

from . import _runtime
from .window_neighbors import window_funcs

MAIN_MODULE = f"{__package__}.windowed_attention"
"""The Warp module of the op (its generic kernels): the one ``warm_cache()`` loads."""

# e^x for the specialised CPU kernels, inlined where wp.exp is a libm call (expf/exp), across
# which the compiler must spill every vector register holding a row. Cody-Waite range
# reduction x = n ln2 + r, |r| <= ln2 / 2 (ln2's high part has few enough bits for n * high to
# be exact), a Taylor polynomial of e^r (degree 7 in float32: truncation 5e-9; degree 13 in
# float64: 5e-18), times 2^n built from exponent bits in two factors (denormal results too).
# Measured max relative error over [-120, 100]: 1.0e-7 in float32 (libm: 6e-8), 2.2e-16 in
# float64 (as libm); NaN -> NaN, +-inf -> inf / 0. CUDA builds keep the device's expf / exp.
_EXP_SNIPPET = {
    "float32": """
#if defined(__CUDA_ARCH__)
    return expf(x);
#else
    if (!(x == x)) return x;
    if (x > 88.8f) return INFINITY;
    if (x < -104.0f) return 0.0f;
    const float n = __builtin_floorf(x * 1.44269504088896341f + 0.5f);
    const float r = (x - n * 0.693145751953125f) - n * 1.42860682030941723212e-6f;
    float p = 1.98412698412698413e-4f;
    p = p * r + 1.38888888888888889e-3f;
    p = p * r + 8.33333333333333333e-3f;
    p = p * r + 4.16666666666666667e-2f;
    p = p * r + 1.66666666666666667e-1f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int ni = (int)n;
    const int n1 = ni >> 1;
    const unsigned int b1 = (unsigned int)(n1 + 127) << 23;
    const unsigned int b2 = (unsigned int)(ni - n1 + 127) << 23;
    float f1, f2;
    __builtin_memcpy(&f1, &b1, 4);
    __builtin_memcpy(&f2, &b2, 4);
    return p * f1 * f2;
#endif
""",
    "float64": """
#if defined(__CUDA_ARCH__)
    return exp(x);
#else
    if (!(x == x)) return x;
    if (x > 709.8) return INFINITY;
    if (x < -745.2) return 0.0;
    const double n = __builtin_floor(x * 1.44269504088896338700e+00 + 0.5);
    const double r = (x - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
    double p = 1.0 / 6227020800.0;
    p = p * r + 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const long long ni = (long long)n;
    const long long n1 = ni >> 1;
    const unsigned long long b1 = (unsigned long long)(n1 + 1023) << 52;
    const unsigned long long b2 = (unsigned long long)(ni - n1 + 1023) << 52;
    double f1, f2;
    __builtin_memcpy(&f1, &b1, 8);
    __builtin_memcpy(&f2, &b2, 8);
    return p * f1 * f2;
#endif
""",
}

ROW_LANES = 8
"""Width of the lane vectors of a row in the specialised kernels (see ``row_kernels``)."""

SPECIALISED_HEAD_DIMS = (16, 32, 48, 64, 96, 128)
"""Head dims C with CPU kernels specialised at compile time; every other C (and CUDA) runs the
generic kernels. Each C is compiled on its first use (about a second per C on 2 cores)."""

PART_CHUNK = 32
"""Tokens per chunk of the interleaved split of the specialised kernels over CPU threads."""

PRELOADED_HEAD_DIMS = (48,)
"""Specialised C compiled into the op's main Warp module (MAIN_MODULE), so that
``warm_cache()`` covers them; the op's ``_kernels()`` defines them before that module loads;
the other specialised C each get a module of their own (adding them to the main module would
change its hash and recompile it)."""


@functools.cache
def _fast_exp() -> Any:
    """The Warp function ``fast_exp(x)`` (float32 and float64 overloads, see _EXP_SNIPPET)."""
    wp = _runtime.warp()

    @wp.func_native(_EXP_SNIPPET["float32"])
    def fast_exp(x: wp.float32) -> wp.float32: ...

    @wp.func_native(_EXP_SNIPPET["float64"])
    def fast_exp(x: wp.float64) -> wp.float64: ...  # noqa: F811  (Warp overload)

    return fast_exp


@functools.cache
def row_kernels(head_dim: int) -> SimpleNamespace:
    """CPU kernels for one head dim C in SPECIALISED_HEAD_DIMS, float32 and float64 overloads.

    A (q, k, v, ...) row [t, h, :] is one (C / ROW_LANES, ROW_LANES) Warp matrix, so every row
    operation is a fixed-length loop over eight-wide lane vectors: LLVM turns those into SIMD
    instructions, and a dot product keeps ROW_LANES independent partial sums (the generic
    kernels' runtime-length, strided element loops run scalar). Same algorithm and one-writer
    backward as the generic kernels, plus:

    - the backward recognises a token without candidates by lse = -inf (the forward's value
      exactly for an empty candidate set) and writes its zero gradients without walking its
      window (66% of the paper rig's tokens);
    - the backward's exponentials are ``fast_exp`` (inlined, see _EXP_SNIPPET), so the rows it
      holds in vector registers are not spilled around two libm calls per pair and head (the
      backward kernel about 10% faster; in the forward the same change measured slower, so
      it keeps wp.exp);
    - each kernel takes (part, n_parts) first and handles token part_token(part, n_parts,
      tid) (``_runtime.launch_parallel``), so that the candidate-rich stretches of tokens
      (image overlaps) are shared evenly between the threads.
    """
    wp = _runtime.warp()
    funcs = window_funcs()
    window_span, segment_bounds, is_candidate = (
        funcs.window_span,
        funcs.segment_bounds,
        funcs.is_candidate,
    )
    module = MAIN_MODULE if head_dim in PRELOADED_HEAD_DIMS else f"{MAIN_MODULE}_c{head_dim}"
    n_chunks = head_dim // ROW_LANES
    fast_exp = _fast_exp()

    @wp.func(module=module)
    def row_dot(a: Any, b: Any):
        """<a, b> of two rows: ROW_LANES partial sums over the chunks, then across the lanes."""
        prod = wp.cw_mul(a, b)
        acc = prod[0]
        for i in range(1, n_chunks):
            acc = acc + prod[i]
        return ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))

    @wp.func(module=module)
    def part_token(part: int, n_parts: int, i: int):
        """Token of task i of part ``part``: the parts take turns over chunks of PART_CHUNK
        tokens (chunk c goes to part c mod n_parts), which spreads the work evenly."""
        return ((i // PART_CHUNK) * n_parts + part) * PART_CHUNK + i % PART_CHUNK

    @wp.kernel(enable_backward=False, module=module)
    def attention_fwd(
        part: int,
        n_parts: int,
        q: wp.array2d(dtype=Any),
        k: wp.array2d(dtype=Any),
        v: wp.array2d(dtype=Any),
        cell: wp.array(dtype=wp.int64),
        image_id: wp.array(dtype=wp.int64),
        order: wp.array(dtype=wp.int64),
        offsets: wp.array(dtype=wp.int64),
        n_theta: int,
        n_h: int,
        r: int,
        exclude_same_image: bool,
        scale: Any,
        out: wp.array2d(dtype=Any),
        lse: wp.array2d(dtype=Any),
        total: wp.array2d(dtype=Any),
    ):
        """Online softmax over S(t), all heads per window walk.

        While walking, lse[t, h] holds the running maximum and total[t, h] the sum of
        exp(s - running maximum); out[t, h] accumulates the weighted values.
        """
        t = part_token(part, n_parts, wp.tid())
        if t >= q.shape[0]:
            return
        n_heads = q.shape[1]
        zero = type(scale)(0.0)
        for h in range(n_heads):
            out[t, h] = out.dtype()
            lse[t, h] = type(scale)(-wp.inf)
            total[t, h] = zero
        cell_t = cell[t]
        if cell_t < wp.int64(0):
            return
        frame_base, row_first, row_last, start, end0, end1 = window_span(cell_t, n_theta, n_h, r)
        for row in range(row_first, row_last + 1):
            for segment in range(2):
                begin, end = segment_bounds(
                    offsets, frame_base, row, n_theta, segment, start, end0, end1
                )
                for p in range(begin, end):
                    j = int(order[p])
                    if is_candidate(t, j, image_id, exclude_same_image):
                        for h in range(n_heads):
                            s = scale * row_dot(q[t, h], k[j, h])
                            running_max = lse[t, h]
                            if s > running_max:
                                # the maximum moved: rescale (exp(-inf) = 0 at the first one)
                                correction = wp.exp(running_max - s)
                                total[t, h] = total[t, h] * correction
                                out[t, h] = out[t, h] * correction
                                lse[t, h] = s
                                running_max = s
                            weight = wp.exp(s - running_max)
                            total[t, h] = total[t, h] + weight
                            out[t, h] = out[t, h] + weight * v[j, h]
        for h in range(n_heads):
            if total[t, h] > zero:
                out[t, h] = out[t, h] * (type(scale)(1.0) / total[t, h])
                lse[t, h] = lse[t, h] + wp.log(total[t, h])

    @wp.kernel(enable_backward=False, module=module)
    def attention_delta(
        part: int,
        n_parts: int,
        grad_out: wp.array2d(dtype=Any),
        out: wp.array2d(dtype=Any),
        lse: wp.array2d(dtype=Any),
        delta: wp.array2d(dtype=Any),
    ):
        """delta[t, h] = <dO[t, h], O[t, h]>; 0 without candidates (lse = -inf: never read)."""
        t = part_token(part, n_parts, wp.tid())
        if t >= out.shape[0]:
            return
        for h in range(out.shape[1]):
            if lse[t, h] == type(lse[t, h])(-wp.inf):
                delta[t, h] = type(lse[t, h])(0.0)
            else:
                delta[t, h] = row_dot(grad_out[t, h], out[t, h])

    @wp.kernel(enable_backward=False, module=module)
    def attention_bwd(
        part: int,
        n_parts: int,
        grad_out: wp.array2d(dtype=Any),
        q: wp.array2d(dtype=Any),
        k: wp.array2d(dtype=Any),
        v: wp.array2d(dtype=Any),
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
        dq: wp.array2d(dtype=Any),
        dk: wp.array2d(dtype=Any),
        dv: wp.array2d(dtype=Any),
    ):
        """dq[x, h] over x's candidates as keys; dk[x, h], dv[x, h] over them as queries.

        lse[x, 0] = -inf means S(x) is empty, so x is nobody's candidate either (the relation
        is symmetric) and all its gradients are zero.
        """
        x = part_token(part, n_parts, wp.tid())
        if x >= q.shape[0]:
            return
        n_heads = q.shape[1]
        for h in range(n_heads):
            dq[x, h] = dq.dtype()
            dk[x, h] = dk.dtype()
            dv[x, h] = dv.dtype()
        cell_x = cell[x]
        if cell_x < wp.int64(0) or lse[x, 0] == type(scale)(-wp.inf):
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
                        for h in range(n_heads):
                            # x as the query, y as its key
                            k_y = k[y, h]
                            p_xy = fast_exp(scale * row_dot(q[x, h], k_y) - lse[x, h])
                            ds_xy = scale * p_xy * (row_dot(grad_out[x, h], v[y, h]) - delta[x, h])
                            # y as the query, x as its key
                            grad_out_y = grad_out[y, h]
                            p_yx = fast_exp(scale * row_dot(q[y, h], k[x, h]) - lse[y, h])
                            ds_yx = scale * p_yx * (row_dot(grad_out_y, v[x, h]) - delta[y, h])
                            dq[x, h] = dq[x, h] + ds_xy * k_y
                            dk[x, h] = dk[x, h] + ds_yx * q[y, h]
                            dv[x, h] = dv[x, h] + p_yx * grad_out_y

    kernels = SimpleNamespace(row_types={}, attention_fwd={}, attention_delta={}, attention_bwd={})
    for torch_dtype, real in _runtime.float_types(wp).items():
        row_type = wp.types.matrix(shape=(n_chunks, ROW_LANES), dtype=real)
        rows, vectors = wp.array2d(dtype=row_type), wp.array2d(dtype=real)
        kernels.row_types[torch_dtype] = row_type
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
            attention_delta, {"grad_out": rows, "out": rows, "lse": vectors, "delta": vectors}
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


def as_rows(tensor: torch.Tensor, row_type: Any) -> Any:
    """Zero-copy view of a contiguous (T, H, C) tensor as a (T, H) Warp array of row matrices."""
    n_tokens, n_heads, head_dim = tensor.shape
    shape = (n_tokens, n_heads, head_dim // ROW_LANES, ROW_LANES)
    return _runtime.wrap(tensor.view(shape), row_type)


def rows_fwd(
    rows: SimpleNamespace,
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
    """windowed_attention_fwd through the specialised kernels ``rows`` (same arguments).

    Returns out (T, H, C) and lse (T, H), q.dtype.
    """
    device = q.device
    n_tokens, n_heads, head_dim = q.shape
    row_type = rows.row_types[q.dtype]
    out = torch.empty((n_tokens, n_heads, head_dim), dtype=q.dtype, device=device)
    lse = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    total = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    q_rows, k_rows, v_rows, out_rows = (as_rows(t, row_type) for t in (q, k, v, out))
    _runtime.launch_parallel(
        rows.attention_fwd[q.dtype],
        n_tokens,
        [q_rows, k_rows, v_rows, cell, image_id, order, offsets, n_theta, n_h, (window - 1) // 2]
        + [exclude_same_image, scale, out_rows, lse, total],
        device,
        PART_CHUNK,
    )
    return out, lse


def rows_bwd(
    rows: SimpleNamespace,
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
    """windowed_attention_bwd through the specialised kernels ``rows`` (same arguments).

    Returns dq, dk, dv (T, H, C), q.dtype.
    """
    device = q.device
    n_tokens, n_heads, _ = q.shape
    row_type = rows.row_types[q.dtype]
    grad_out_rows, q_rows, k_rows, v_rows, out_rows = (
        as_rows(t, row_type) for t in (grad_out, q, k, v, out)
    )
    delta = torch.empty((n_tokens, n_heads), dtype=q.dtype, device=device)
    dq, dk, dv = (torch.empty_like(q) for _ in range(3))
    # D first, then the gradients, in one parallel region (a barrier between the two)
    _runtime.launch_parallel_steps(
        [
            (rows.attention_delta[q.dtype], [grad_out_rows, out_rows, lse, delta]),
            (
                rows.attention_bwd[q.dtype],
                [grad_out_rows, q_rows, k_rows, v_rows, lse, delta, cell, image_id, order]
                + [offsets, n_theta, n_h, (window - 1) // 2, exclude_same_image, scale]
                + [as_rows(t, row_type) for t in (dq, dk, dv)],
            ),
        ],
        n_tokens,
        device,
        PART_CHUNK,
    )
    return dq, dk, dv
