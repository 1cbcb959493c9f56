"""The Triton kernels of the windowed attention (docs/spec.md section 4): forward, dQ pass and
dK/dV pass, all walking the grid in strips of cells as the CUDA tiled kernels do.

A program takes one strip (``S`` consecutive cells of one grid row, the last strip of a row
shorter where ``S`` does not divide ``n_theta``) and one head. The strip's tokens are one run of
sorted positions ``[offsets[c0], offsets[c0 + n])`` and its window (rows ``v - r .. v + r``
clipped to the grid, columns ``a .. a + len - 1`` mod ``n_theta`` with ``a = u0 - r`` and ``len``
one cell window's columns plus ``n - 1``) is, row by row, one range of sorted positions, two
where it wraps past ``n_theta``. The host keeps ``len <= n_theta`` (``S + 2r <= n_theta``, else
``S = 1``), so a strip window never meets itself around the cylinder; with ``n_theta <= 2r`` a
cell window is the whole row (``len1 = n_theta``), which is the de-duplication of
docs/spec.md section 3. A pair (query at strip column ``i``, key at window column ``x``) is in
the relation exactly when ``0 <= x - i < len1`` and, with ``EXCLUDE``, the cameras differ; the
relation is symmetric, so the dK/dV pass walks a key's own window with the same test.

Tokens of the strip are taken in tiles of ``BLOCK_M`` rows; the window's keys, its ranges
concatenated in order (rows ascending, part 0 before part 1: one run of key indices, as the
CUDA kernels' chunks), in blocks of ``BLOCK_N``, so a block may span several rows (every key of
the window lies within r rows of every query of the strip: only the column test remains);
K/V (or Q/dO) rows are gathered through ``order``. Softmax is
online in float32 in the exp2 domain. Every output row has one writer and a fixed order of
blocks: no atomics, bit-identical run to run. Head dims are padded to ``BLOCK_C`` (a power of
two, at least 16) with masks.
"""

from __future__ import annotations

import triton
import triton.language as tl

# log2(e): the host passes scale * LOG2E, the exp2-domain scale. Inside the kernels the
# constants are literals (log2(e) and ln(2)), not globals, so that Inductor, which copies a
# user kernel's source into its generated module, needs nothing else from this one.
LOG2E = 1.4426950408889634


@triton.jit
def _strip_geometry(pid, S, strips_per_row, n_theta, n_h, r, len1):
    """Strip ``pid``: first cell c0, its cell count n, window start a, window columns ln,
    offsets index of the first window row's cell u = 0, and the number of window rows."""
    row = pid // strips_per_row
    u0 = (pid - row * strips_per_row) * S
    n = tl.minimum(S, n_theta - u0)
    c0 = row * n_theta + u0
    f = row // n_h
    v = row - f * n_h
    v_lo = tl.maximum(v - r, 0)
    v_hi = tl.minimum(v + r, n_h - 1)
    a = ((u0 - r) % n_theta + n_theta) % n_theta
    ln = len1 + n - 1
    first_row = (f * n_h + v_lo) * n_theta
    return c0, n, a, ln, first_row, v_hi - v_lo + 1


@triton.jit
def _window_ranges(offsets_ptr, first_row, n_rows, a, ln, n_theta, RANGES: tl.constexpr):
    """Bounds of every range of the strip window, loaded at once (one round of loads instead
    of one per range): range j is window row j // 2, part j % 2 (part 1 the columns past the
    wrap, empty where the row does not wrap). Returns (j, begin, end) vectors of RANGES
    lanes; lanes past 2 n_rows are empty."""
    jr = tl.arange(0, RANGES)
    live = jr < 2 * n_rows
    rb = first_row + (jr // 2) * n_theta
    wraps = a + ln > n_theta
    first = jr % 2 == 0
    b_idx = tl.where(first, rb + a, rb)
    e_idx = tl.where(first, tl.where(wraps, rb + n_theta, rb + a + ln),
                     rb + tl.maximum(a + ln - n_theta, 0))
    begin = tl.load(offsets_ptr + b_idx, mask=live, other=0)
    end = tl.load(offsets_ptr + e_idx, mask=live, other=0)
    end = tl.where(first | wraps, end, begin)
    return jr, begin, end


@triton.jit
def _window_keys(offsets_ptr, first_row, n_rows, a, ln, n_theta, RANGES: tl.constexpr):
    """The strip window as one run of key indices 0 .. n_keys - 1 over its ranges in order
    (rows ascending, part 0 before part 1): per range lane its first key index ``start`` and
    ``shift`` = sorted position - key index; and n_keys."""
    jr, begin, end = _window_ranges(offsets_ptr, first_row, n_rows, a, ln, n_theta, RANGES)
    # positions fit int32 (the host refuses T >= 2^31): half the registers of int64 here
    begin = begin.to(tl.int32)
    end = end.to(tl.int32)
    count = end - begin
    start = tl.cumsum(count, axis=0) - count
    return jr, start, begin - start, tl.sum(count, axis=0)


@triton.jit
def _key_positions(k0, n_keys, jr, start, shift, BLOCK_N: tl.constexpr):
    """Sorted positions of window keys k0 .. k0 + BLOCK_N - 1 and which exist. A key's range
    is the last with start <= key (starts ascend; empty ranges share the next one's start,
    and lanes past the window start at n_keys)."""
    kk = k0 + tl.arange(0, BLOCK_N)
    live = kk < n_keys
    idx = tl.sum((start[None, :] <= kk[:, None]).to(tl.int32), axis=1) - 1
    pos = kk + tl.sum(tl.where(jr[None, :] == idx[:, None], shift[None, :], 0), axis=1)
    return pos, live


@triton.jit
def _window_column(cell, a, n_theta):
    """Window column (strip coordinates) of tokens with these cells."""
    x = cell % n_theta - a
    return tl.where(x < 0, x + n_theta, x)


@triton.jit
def _strip_window(pid, offsets_ptr, S, strips_per_row, n_theta, n_h, r, len1,
                  RANGES: tl.constexpr):
    """Strip ``pid``: its first cell c0, window start a, the sorted positions [b, e) of its
    tokens, and its window as one run of keys (jr, start, shift, n_keys: see _window_keys)."""
    c0, n, a, ln, first_row, n_rows = _strip_geometry(
        pid, S, strips_per_row, n_theta, n_h, r, len1)
    b = tl.load(offsets_ptr + c0)
    e = tl.load(offsets_ptr + c0 + n)
    jr, start, shift, n_keys = _window_keys(offsets_ptr, first_row, n_rows, a, ln, n_theta,
                                            RANGES)
    return c0, a, b, e, jr, start, shift, n_keys


@triton.jit
def _strip_tile(m0, e, c0, order_ptr, cell_ptr, img_ptr, row_stride, h, C,
                BLOCK_M: tl.constexpr):
    """The strip's tokens at sorted positions m0 .. m0 + BLOCK_M - 1 (those below e exist):
    which exist, their token ids, strip columns, cameras and offsets of their (h) rows."""
    p = m0 + tl.arange(0, BLOCK_M)
    m = p < e
    t = tl.load(order_ptr + p, mask=m, other=0)
    i = tl.load(cell_ptr + t, mask=m, other=0) - c0
    img = tl.load(img_ptr + t, mask=m, other=0)
    row = t * row_stride + h * C
    return m, t, i, img, row


@triton.jit
def _window_block(k0, n_keys, jr, start, shift, order_ptr, cell_ptr, img_ptr, a, n_theta, len1,
                  i, m, img, row_stride, h, C, EXCLUDE: tl.constexpr, BLOCK_N: tl.constexpr):
    """Window keys k0 .. k0 + BLOCK_N - 1 against a strip tile (strip columns i, existence m,
    cameras img, each (BLOCK_M,)): the keys' token ids, existence and row offsets (BLOCK_N,),
    and the (BLOCK_M, BLOCK_N) mask of pairs in the relation."""
    pk, km = _key_positions(k0, n_keys, jr, start, shift, BLOCK_N)
    tk = tl.load(order_ptr + pk, mask=km, other=0)
    xk = _window_column(tl.load(cell_ptr + tk, mask=km, other=0), a, n_theta)
    dx = xk[None, :] - i[:, None]
    ok = m[:, None] & km[None, :] & (dx >= 0) & (dx < len1)
    if EXCLUDE:
        imgk = tl.load(img_ptr + tk, mask=km, other=0)
        ok = ok & (imgk[None, :] != img[:, None])
    krow = tk * row_stride + h * C
    return tk, km, krow, ok


@triton.jit
def _load_rows(x_ptr, y_ptr, row, m, offs_c, cmask):
    """Rows ``row`` (where m) of x and y, (len(row), BLOCK_C) zero-padded, and their mask."""
    mask = m[:, None] & cmask[None, :]
    x = tl.load(x_ptr + row[:, None] + offs_c[None, :], mask=mask, other=0.0)
    y = tl.load(y_ptr + row[:, None] + offs_c[None, :], mask=mask, other=0.0)
    return x, y, mask


@triton.jit
def _dot_t(x, y, IEEE: tl.constexpr):
    """x @ y^T in float32; IEEE (float32 inputs): full float32 products, no TF32."""
    if IEEE:
        d = tl.dot(x, tl.trans(y), input_precision="ieee")
    else:
        d = tl.dot(x, tl.trans(y))
    return d


@triton.jit
def _dot_p(p, x, IEEE: tl.constexpr):
    """p @ x for float32 p: in float32 where IEEE, else with p rounded to x's dtype (the
    tensor-core path of low precision)."""
    if IEEE:
        d = tl.dot(p, x.to(tl.float32), input_precision="ieee")
    else:
        d = tl.dot(p.to(x.dtype), x)
    return d


@triton.jit
def attention_fwd_kernel(
    q_ptr, k_ptr, v_ptr, cell_ptr, img_ptr, order_ptr, offsets_ptr, out_ptr, lse_ptr,
    H, C, n_theta, n_h, r, len1, S, strips_per_row, scale_log2,
    EXCLUDE: tl.constexpr, IEEE: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    BLOCK_C: tl.constexpr, RANGES: tl.constexpr,
):
    """out[t, h] and lse[t, h] of the strip's tokens t, for head program_id(1)."""
    pid = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    c0, a, qb, qe, jr, start, shift, n_keys = _strip_window(
        pid, offsets_ptr, S, strips_per_row, n_theta, n_h, r, len1, RANGES)
    row_stride = H * C
    offs_c = tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    for m0 in range(qb, qe, BLOCK_M):
        qm, tq, iq, imgq, qrow = _strip_tile(m0, qe, c0, order_ptr, cell_ptr, img_ptr,
                                             row_stride, h, C, BLOCK_M)
        qt = tl.load(q_ptr + qrow[:, None] + offs_c[None, :],
                     mask=qm[:, None] & cmask[None, :], other=0.0)
        m_i = tl.full([BLOCK_M], float("-inf"), tl.float32)
        l_i = tl.zeros([BLOCK_M], tl.float32)
        acc = tl.zeros([BLOCK_M, BLOCK_C], tl.float32)
        for k0 in range(0, n_keys, BLOCK_N):
            tk, km, krow, ok = _window_block(k0, n_keys, jr, start, shift, order_ptr, cell_ptr,
                                             img_ptr, a, n_theta, len1, iq, qm, imgq,
                                             row_stride, h, C, EXCLUDE, BLOCK_N)
            kt, vt, _ = _load_rows(k_ptr, v_ptr, krow, km, offs_c, cmask)
            s = _dot_t(qt, kt, IEEE)
            s = tl.where(ok, s * scale_log2, float("-inf"))
            m_new = tl.maximum(m_i, tl.max(s, axis=1))
            ref = tl.where(m_new == float("-inf"), 0.0, m_new)  # no (-inf) - (-inf)
            alpha = tl.exp2(m_i - ref)
            p = tl.exp2(s - ref[:, None])
            l_i = l_i * alpha + tl.sum(p, axis=1)
            pv = _dot_p(p, vt, IEEE)
            acc = acc * alpha[:, None] + pv
            m_i = m_new
        has = l_i > 0.0
        inv = tl.where(has, 1.0 / tl.where(has, l_i, 1.0), 0.0)
        o = acc * inv[:, None]
        tl.store(out_ptr + qrow[:, None] + offs_c[None, :], o.to(out_ptr.dtype.element_ty),
                 mask=qm[:, None] & cmask[None, :])
        lse2 = m_i + tl.log2(tl.where(has, l_i, 1.0))
        lse = tl.where(has, lse2 * 0.6931471805599453, float("-inf"))
        tl.store(lse_ptr + tq * H + h, lse, mask=qm)


@triton.jit
def attention_bwd_dq_kernel(
    q_ptr, k_ptr, v_ptr, do_ptr, o_ptr, lse_ptr, cell_ptr, img_ptr, order_ptr, offsets_ptr,
    dq_ptr, delta_ptr,
    H, C, n_theta, n_h, r, len1, S, strips_per_row, scale, scale_log2,
    EXCLUDE: tl.constexpr, IEEE: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    BLOCK_C: tl.constexpr, RANGES: tl.constexpr,
):
    """dQ of the strip's tokens as queries over their candidates, and D = rowsum(dO * O)
    of the same rows (written for the dK/dV pass)."""
    pid = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    c0, a, qb, qe, jr, start, shift, n_keys = _strip_window(
        pid, offsets_ptr, S, strips_per_row, n_theta, n_h, r, len1, RANGES)
    row_stride = H * C
    offs_c = tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    for m0 in range(qb, qe, BLOCK_M):
        qm, tq, iq, imgq, qrow = _strip_tile(m0, qe, c0, order_ptr, cell_ptr, img_ptr,
                                             row_stride, h, C, BLOCK_M)
        qt, dot_, rmask = _load_rows(q_ptr, do_ptr, qrow, qm, offs_c, cmask)
        ot = tl.load(o_ptr + qrow[:, None] + offs_c[None, :], mask=rmask, other=0.0)
        delta = tl.sum(dot_.to(tl.float32) * ot.to(tl.float32), axis=1)
        tl.store(delta_ptr + tq * H + h, delta, mask=qm)
        lse2 = tl.load(lse_ptr + tq * H + h, mask=qm, other=0.0) * 1.4426950408889634
        dq = tl.zeros([BLOCK_M, BLOCK_C], tl.float32)
        for k0 in range(0, n_keys, BLOCK_N):
            tk, km, krow, ok = _window_block(k0, n_keys, jr, start, shift, order_ptr, cell_ptr,
                                             img_ptr, a, n_theta, len1, iq, qm, imgq,
                                             row_stride, h, C, EXCLUDE, BLOCK_N)
            kt, vt, _ = _load_rows(k_ptr, v_ptr, krow, km, offs_c, cmask)
            s = _dot_t(qt, kt, IEEE)
            dp = _dot_t(dot_, vt, IEEE)
            p = tl.where(ok, tl.exp2(s * scale_log2 - lse2[:, None]), 0.0)
            ds = p * (dp - delta[:, None])
            dq += _dot_p(ds, kt, IEEE)
        tl.store(dq_ptr + qrow[:, None] + offs_c[None, :],
                 (dq * scale).to(dq_ptr.dtype.element_ty), mask=rmask)


@triton.jit
def attention_bwd_dkdv_kernel(
    q_ptr, k_ptr, v_ptr, do_ptr, lse_ptr, delta_ptr, cell_ptr, img_ptr, order_ptr,
    offsets_ptr, dk_ptr, dv_ptr,
    H, C, n_theta, n_h, r, len1, S, strips_per_row, scale, scale_log2,
    EXCLUDE: tl.constexpr, IEEE: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    BLOCK_C: tl.constexpr, RANGES: tl.constexpr,
):
    """dK and dV of the strip's tokens as keys, over their own window's tokens as queries
    (the relation is symmetric): dV_j = sum_t P_tj dO_t, dK_j = scale sum_t dS_tj Q_t."""
    pid = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    c0, a, kb, ke, jr, start, shift, n_keys = _strip_window(
        pid, offsets_ptr, S, strips_per_row, n_theta, n_h, r, len1, RANGES)
    row_stride = H * C
    offs_c = tl.arange(0, BLOCK_C)
    cmask = offs_c < C
    for m0 in range(kb, ke, BLOCK_M):
        km, tk, ik, imgk, krow = _strip_tile(m0, ke, c0, order_ptr, cell_ptr, img_ptr,
                                             row_stride, h, C, BLOCK_M)
        kt, vt, rmask = _load_rows(k_ptr, v_ptr, krow, km, offs_c, cmask)
        dk = tl.zeros([BLOCK_M, BLOCK_C], tl.float32)
        dv = tl.zeros([BLOCK_M, BLOCK_C], tl.float32)
        for k0 in range(0, n_keys, BLOCK_N):
            tq, qm, qrow, ok = _window_block(k0, n_keys, jr, start, shift, order_ptr, cell_ptr,
                                             img_ptr, a, n_theta, len1, ik, km, imgk,
                                             row_stride, h, C, EXCLUDE, BLOCK_N)
            qt, dot_, _ = _load_rows(q_ptr, do_ptr, qrow, qm, offs_c, cmask)
            lse2 = tl.load(lse_ptr + tq * H + h, mask=qm, other=0.0) * 1.4426950408889634
            delta = tl.load(delta_ptr + tq * H + h, mask=qm, other=0.0)
            s = _dot_t(kt, qt, IEEE)
            dp = _dot_t(vt, dot_, IEEE)
            # masked pairs may hold lse = -inf (a query with no candidates): where, not *
            p = tl.where(ok, tl.exp2(s * scale_log2 - lse2[None, :]), 0.0)
            ds = p * (dp - delta[None, :])
            dv += _dot_p(p, dot_, IEEE)
            dk += _dot_p(ds, qt, IEEE)
        tl.store(dk_ptr + krow[:, None] + offs_c[None, :],
                 (dk * scale).to(dk_ptr.dtype.element_ty), mask=rmask)
        tl.store(dv_ptr + krow[:, None] + offs_c[None, :], dv.to(dv_ptr.dtype.element_ty),
                 mask=rmask)


__all__ = [
    "LOG2E",
    "attention_bwd_dkdv_kernel",
    "attention_bwd_dq_kernel",
    "attention_fwd_kernel",
]
