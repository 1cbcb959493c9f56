"""windowed_attention forward and backward, pure torch (docs/spec.md section 4).

Each chunk gathers a padded (Q, M, H, C) block of its queries' candidates in canonical
order and reduces over M: the same inputs give the same chunks and the same reduction
order, so results are bit-identical run to run on one device. float16/bfloat16 inputs are
computed in float32 and cast back.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import window as _window
from .window import candidate_block


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


# The attention's own budget (a module attribute, so tests can shrink it alone).
CHUNK_ELEMENTS = _window.CHUNK_ELEMENTS


def _chunks(cell: Tensor, offsets: Tensor, n_theta: int, n_h: int, window: int, per_pair: int):
    """Query chunks whose gathered (Q, M, H, C) blocks hold at most CHUNK_ELEMENTS values."""
    budget = max(1, CHUNK_ELEMENTS // per_pair)
    return _window.window_chunks(cell, offsets, n_theta, n_h, window, budget)


def windowed_attention_fwd(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
) -> tuple[Tensor, Tensor]:
    """Softmax attention of every query over its window candidates.

    Args:
        q, k, v: (T, H, C) float16/bfloat16/float32/float64, one dtype.
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.
        scale: multiplies <q, k>.

    Returns:
        out (T, H, C) q.dtype (0 for invalid queries and empty candidate sets) and
        lse (T, H) float32, float64 for float64 inputs (-inf where out is 0).
    """
    n_tokens, n_heads, head_dim = q.shape
    acc = _compute_dtype(q.dtype)
    out = torch.zeros(n_tokens, n_heads, head_dim, dtype=acc, device=q.device)
    lse = torch.full((n_tokens, n_heads), float("-inf"), dtype=acc, device=q.device)
    for query in _chunks(cell, offsets, n_theta, n_h, window, n_heads * head_dim):
        index, mask = candidate_block(
            query, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
        )
        qc = q[query].to(acc)
        kc = k[index].to(acc)  # (Q, M, H, C)
        vc = v[index].to(acc)
        s = torch.einsum("qhc,qmhc->qhm", qc, kc) * scale
        s = s.masked_fill(~mask[:, None, :], float("-inf"))
        m = s.amax(dim=2, keepdim=True)
        m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
        p = torch.exp(s - m)
        denom = p.sum(dim=2)  # (Q, H)
        has = denom > 0
        o = torch.einsum("qhm,qmhc->qhc", p, vc)
        o = torch.where(has[..., None], o / torch.where(has, denom, 1.0)[..., None], 0.0)
        out[query] = o
        lse[query] = torch.where(has, m[..., 0] + torch.log(denom), float("-inf"))
    return out.to(q.dtype), lse


def windowed_attention_bwd(
    grad_out: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    out: Tensor,
    lse: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients of windowed_attention_fwd with respect to q, k and v.

    With P_tj = exp(s_tj - lse_t), dP_tj = <dO_t, V_j>, D_t = <dO_t, O_t>:
    dQ_t = scale sum_{j in S(t)} P_tj (dP_tj - D_t) K_j over the query's candidates, and
    dK_j = scale sum_{t in S(j)} P_tj (dP_tj - D_t) Q_t, dV_j = sum_{t in S(j)} P_tj dO_t
    over the key's own candidates (the relation is symmetric), so nothing is scattered.

    Args:
        grad_out, q, k, v, out: (T, H, C) one dtype; lse: (T, H) as the forward returned.
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.

    Returns:
        dq, dk, dv (T, H, C) q.dtype; zero for tokens without candidates.
    """
    n_tokens, n_heads, head_dim = q.shape
    acc = _compute_dtype(q.dtype)
    do = grad_out.to(acc)
    delta = (do * out.to(acc)).sum(dim=2)  # (T, H)
    lse = lse.to(acc)
    dq = torch.zeros(n_tokens, n_heads, head_dim, dtype=acc, device=q.device)
    dk = torch.zeros_like(dq)
    dv = torch.zeros_like(dq)
    for tok in _chunks(cell, offsets, n_theta, n_h, window, n_heads * head_dim):
        index, mask = candidate_block(
            tok, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
        )
        keep = mask[:, None, :]
        # Query side: tok are queries t, index their candidate keys j.
        qt, dot = q[tok].to(acc), do[tok]
        kj, vj = k[index].to(acc), v[index].to(acc)  # (Q, M, H, C)
        s = torch.einsum("qhc,qmhc->qhm", qt, kj) * scale
        p = torch.where(keep, torch.exp(s - lse[tok][..., None]), 0.0)
        dp = torch.einsum("qhc,qmhc->qhm", dot, vj)
        ds = p * (dp - delta[tok][..., None])
        dq[tok] = torch.einsum("qhm,qmhc->qhc", ds, kj) * scale
        # Key side: tok are keys j, index the queries t that have j as a candidate.
        kt, vt = k[tok].to(acc), v[tok].to(acc)
        qi, doi = q[index].to(acc), do[index]  # (Q, M, H, C)
        s = torch.einsum("qhc,qmhc->qhm", kt, qi) * scale
        lse_i = lse[index].permute(0, 2, 1)  # (Q, H, M)
        p = torch.where(keep, torch.exp(s - torch.where(keep, lse_i, 0.0)), 0.0)
        dv[tok] = torch.einsum("qhm,qmhc->qhc", p, doi)
        dp = torch.einsum("qhc,qmhc->qhm", vt, doi)
        ds = p * (dp - delta[index].permute(0, 2, 1))
        dk[tok] = torch.einsum("qhm,qmhc->qhc", ds, qi) * scale
    return dq.to(q.dtype), dk.to(q.dtype), dv.to(q.dtype)
