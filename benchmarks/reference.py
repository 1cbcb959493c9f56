"""The exactness check's reference: float64 windowed attention on a sample of tokens, from the
pairwise window rule of ``benchmarks.inputs`` (docs/spec.md section 3 written out, sharing no
code with any backend), so that every exact method, the first one included, is compared with
something it was not built from.

A full reference at 1M tokens would be a (T, T) problem; the outputs of a query and its dq
depend only on the query's own candidates, and a key's dk and dv only on the queries that see
it, so a sample of queries and a sample of keys are computed exactly: out and dq of
``n_queries`` tokens, dk and dv of ``n_keys`` tokens. The samples favour tokens next to the
theta = +-pi seam (half of them, where there are such tokens with candidates), so that a
missing angular wrap shows up as a difference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from benchmarks.inputs import BenchInputs, WindowTables, radius, window_rule, window_tables
from benchmarks.measure import rel_diff

NAME = "reference"  # the check_ref of every checked row
N_QUERIES = 192
N_KEYS = 24
N_EMPTY = 8  # sampled queries without candidates: their out and dq must be exactly zero
RULE_CHUNK = 1 << 24  # (rows x keys) window-rule evaluations at once


@dataclass
class Reference:
    """Float64 outputs on a token sample.

    queries (Sq,) / keys (Sk,) int64 token indices; out, dq (Sq, H, C) and dk, dv (Sk, H, C)
    float64; pairs: candidate pairs of the sampled queries; seam_pairs: those of them whose
    columns are more than r apart without the wrap (they cross theta = +-pi); counts_agree:
    the sampled queries' pair counts equal the cell-based ``candidate_counts``.
    """

    queries: torch.Tensor
    keys: torch.Tensor
    out: torch.Tensor
    dq: torch.Tensor
    dk: torch.Tensor
    dv: torch.Tensor
    pairs: int
    seam_pairs: int
    counts_agree: bool

    def summary(self) -> dict[str, int | bool]:
        """What the results file records about the reference."""
        return {"queries": self.queries.numel(), "keys": self.keys.numel(),
                "pairs": self.pairs, "seam_pairs": self.seam_pairs,
                "counts_agree": self.counts_agree}

    def diffs(self, pass_: str, outputs: torch.Tensor | tuple[torch.Tensor, ...]
              ) -> dict[str, float]:
        """Relative differences of a method's outputs on the sample: {"out"} for "fwd",
        {"out", "dq", "dk", "dv"} for "fwd+bwd" and "pipeline" ((out, dq, dk, dv) outputs)."""
        if pass_ == "fwd":
            return {"out": rel_diff(outputs[self.queries], self.out)}
        out, dq, dk, dv = outputs
        return {"out": rel_diff(out[self.queries], self.out),
                "dq": rel_diff(dq[self.queries], self.dq),
                "dk": rel_diff(dk[self.keys], self.dk),
                "dv": rel_diff(dv[self.keys], self.dv)}


def _pick(pool: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """Up to ``n`` entries of ``pool`` (1-D, CPU), drawn without replacement."""
    return pool[torch.randperm(pool.numel(), generator=gen)[:n]]


def sample_tokens(inp: BenchInputs, n: int, n_empty: int, seed: int) -> torch.Tensor:
    """(<= n + n_empty,) sorted int64 token indices on the inputs' device: half of ``n``
    among tokens with candidates whose column is within r of the seam, the rest among the
    other tokens with candidates, and ``n_empty`` without any candidate."""
    grid = inp.grid
    gen = torch.Generator().manual_seed(seed)
    r, nt = radius(grid), grid.n_theta
    counts = inp.counts.cpu()
    u = grid.cell.cpu() % nt
    valid = grid.cell.cpu() >= 0
    has = counts > 0
    near_seam = has & valid & ((u < r) | (u >= nt - r))
    seam = _pick(near_seam.nonzero().flatten(), n // 2, gen)
    rest = has.clone()
    rest[seam] = False
    picked = [seam, _pick(rest.nonzero().flatten(), n - seam.numel(), gen),
              _pick((~has).nonzero().flatten(), n_empty, gen)]
    return torch.cat(picked).sort().values.to(inp.device)


def candidate_pairs(grid: Any, tab: WindowTables, rows: torch.Tensor, cols: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, j) int64 positions into ``rows`` / ``cols`` (token indices) where token
    ``cols[j]`` is a candidate of query ``rows[i]`` by ``window_rule`` over ``tab`` (the
    grid's ``window_tables``), rows ascending."""
    r = radius(grid)
    step = max(1, RULE_CHUNK // max(cols.numel(), 1))
    found_i, found_j = [], []
    for a in range(0, rows.numel(), step):
        keep = window_rule(tab, rows[a:a + step, None], cols[None, :], r, grid.n_theta,
                           grid.exclude_same_image)
        i, j = keep.nonzero(as_tuple=True)
        found_i.append(i + a)
        found_j.append(j)
    empty = torch.zeros(0, dtype=torch.int64, device=rows.device)
    return (torch.cat(found_i) if found_i else empty), (torch.cat(found_j) if found_j else empty)


def compute(inp: BenchInputs, *, n_queries: int = N_QUERIES, n_keys: int = N_KEYS,
            n_empty: int = N_EMPTY, seed: int = 0) -> Reference:
    """The float64 reference of ``inp`` (q, k, v, grad_out as drawn, cast up from their
    dtype) on a token sample: softmax rows of every query that is sampled or sees a sampled
    key, each row complete over all its candidates."""
    device = inp.device
    t, h, c = inp.q.shape
    tokens = torch.arange(t, device=device)
    queries = sample_tokens(inp, n_queries, n_empty, seed)
    keys = sample_tokens(inp, n_keys, 0, seed + 1)
    tab = window_tables(inp.grid)
    seers, _ = candidate_pairs(inp.grid, tab, tokens, keys)  # the queries that see a key
    rows = torch.cat([queries, seers]).unique()
    query_slot = torch.full((t,), -1, dtype=torch.int64, device=device)
    query_slot[queries] = torch.arange(queries.numel(), device=device)
    key_slot = torch.full((t,), -1, dtype=torch.int64, device=device)
    key_slot[keys] = torch.arange(keys.numel(), device=device)

    out = torch.zeros(queries.numel(), h, c, dtype=torch.float64, device=device)
    dq = torch.zeros_like(out)
    dk = torch.zeros(keys.numel(), h, c, dtype=torch.float64, device=device)
    dv = torch.zeros_like(dk)
    pair_count = torch.zeros(queries.numel(), dtype=torch.int64, device=device)
    seam_pairs = 0
    u = inp.grid.cell.clamp_min(0) % inp.grid.n_theta
    r, scale = radius(inp.grid), inp.scale
    step = max(1, RULE_CHUNK // t)
    for a in range(0, rows.numel(), step):
        chunk = rows[a:a + step]
        i, key = candidate_pairs(inp.grid, tab, chunk, tokens)
        query = chunk[i]
        qd, kd, vd, gd = (x[idx].double() for x, idx in
                          ((inp.q, query), (inp.k, key), (inp.v, key), (inp.grad_out, query)))
        s = (qd * kd).sum(-1) * scale  # (P, H)
        index = i[:, None].expand(-1, h)
        m = torch.full((chunk.numel(), h), -torch.inf, dtype=torch.float64, device=device)
        m = m.scatter_reduce(0, index, s, "amax")
        e = torch.exp(s - m[i])
        z = torch.zeros_like(m).index_add_(0, i, e)
        p = e / z[i]
        o = torch.zeros(chunk.numel(), h, c, dtype=torch.float64, device=device)
        o.index_add_(0, i, p[..., None] * vd)
        dp = (gd * vd).sum(-1)
        d = torch.zeros_like(m).index_add_(0, i, p * dp)
        ds = p * (dp - d[i])
        g = torch.zeros_like(o).index_add_(0, i, ds[..., None] * kd) * scale
        slot = query_slot[chunk]
        mine = slot >= 0
        out[slot[mine]] = o[mine]
        dq[slot[mine]] = g[mine]
        is_query = query_slot[query] >= 0
        pair_count.index_add_(0, query_slot[query][is_query],
                              torch.ones_like(query[is_query]))
        raw = (u[query] - u[key]).abs()
        seam_pairs += int((is_query & (raw > r)).sum())
        ks = key_slot[key]
        sel = ks >= 0
        dk.index_add_(0, ks[sel], ds[sel][..., None] * qd[sel] * scale)
        dv.index_add_(0, ks[sel], p[sel][..., None] * gd[sel])
    counts_agree = bool(torch.equal(pair_count, inp.counts[queries]))
    return Reference(queries=queries, keys=keys, out=out, dq=dq, dk=dk, dv=dv,
                     pairs=int(pair_count.sum()), seam_pairs=seam_pairs,
                     counts_agree=counts_agree)
