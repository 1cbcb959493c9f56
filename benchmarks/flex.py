"""FlexAttention baselines of the report: exact Flex over bucket-sorted tokens, its BlockMask
either from ``create_block_mask`` or straight from the grid's offsets."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from benchmarks.inputs import BenchInputs, cell_coords, radius, window_rule, window_tables
from benchmarks.methods import Method, qkv_bytes

FLEX_BLOCK = 128

@functools.cache
def _compiled_flex() -> tuple[Callable[..., Any], Callable[..., Any]]:
    """(compiled flex_attention, compiled create_block_mask), built once; the dynamo cache
    limits are raised so that one graph per config and pass never falls back to eager
    (eager flex_attention materialises the full score matrix)."""
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    for name in ("cache_size_limit", "recompile_limit", "accumulated_cache_size_limit",
                 "accumulated_recompile_limit"):
        if hasattr(torch._dynamo.config, name):
            setattr(torch._dynamo.config, name, max(getattr(torch._dynamo.config, name), 256))
    return (torch.compile(flex_attention, dynamic=False),
            torch.compile(create_block_mask, dynamic=False))


@dataclass
class FlexState:
    """Prepared FlexAttention problem over bucket-sorted tokens padded to a multiple of 128.

    gather (T_pad,) int64: token of each sorted position (pads repeat real tokens, masked out);
    inverse (T,) int64: sorted position of each token; block_mask: the BlockMask."""

    gather: torch.Tensor
    inverse: torch.Tensor
    block_mask: Any


class FlexExact(Method):
    """FlexAttention, exact: tokens permuted into bucket order (grid.order), mask_mod = the
    window rule, BlockMask from the compiled ``create_block_mask`` (timed as "grid"),
    compiled ``flex_attention``. Compilation happens in the warm-up and is not timed."""

    name = "flex_exact"
    has_pipeline = True

    def __init__(self) -> None:
        self.pad_head_dim: int | None = None

    def unavailable_reason(self, device: torch.device, dtype: torch.dtype) -> str | None:
        if device.type != "cuda":
            return "FlexAttention runs on CUDA only here (torch has no Flex backward on CPU)"
        try:
            from torch.nn.attention.flex_attention import BlockMask  # noqa: F401
        except ImportError as exc:
            return f"torch {torch.__version__} has no FlexAttention: {exc}"
        return None

    def _mask_mod(self, inp: BenchInputs) -> tuple[Callable[..., torch.Tensor], torch.Tensor, int]:
        """(mask_mod over sorted positions, gather index (T_pad,), T_pad), cached per input."""
        if "flex_mask_mod" not in inp.cache:
            grid = inp.grid
            t = inp.n_tokens
            t_pad = -(-t // FLEX_BLOCK) * FLEX_BLOCK
            positions = torch.arange(t_pad, device=inp.device)
            sorted_token = torch.where(positions < t, grid.order[positions % t], -1)
            tab = window_tables(grid, sorted_token)
            r, nt, excl = radius(grid), grid.n_theta, grid.exclude_same_image

            def mask_mod(b: Any, h: Any, q_idx: torch.Tensor, kv_idx: torch.Tensor
                         ) -> torch.Tensor:
                return window_rule(tab, q_idx, kv_idx, r, nt, excl)

            inp.cache["flex_mask_mod"] = (mask_mod, grid.order[positions % t], t_pad)
        return inp.cache["flex_mask_mod"]

    def _inverse(self, inp: BenchInputs) -> torch.Tensor:
        order = inp.grid.order
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(order.numel(), device=order.device)
        return inverse

    def _block_mask(self, inp: BenchInputs, mask_mod: Callable[..., torch.Tensor],
                    t_pad: int) -> Any:
        _, create_block_mask = _compiled_flex()
        return create_block_mask(mask_mod, None, None, t_pad, t_pad, device=inp.device,
                                 BLOCK_SIZE=FLEX_BLOCK)

    def prepare(self, inp: BenchInputs) -> FlexState:
        mask_mod, gather, t_pad = self._mask_mod(inp)
        return FlexState(gather, self._inverse(inp), self._block_mask(inp, mask_mod, t_pad))

    def _call(self, inp: BenchInputs, state: FlexState, q: torch.Tensor, k: torch.Tensor,
              v: torch.Tensor, pad: int) -> torch.Tensor:
        """Sorted, padded, heads-first flex_attention; ``pad`` > 0 zero-pads the head dim to
        ``pad`` (scores and the first C output channels are unchanged)."""
        flex, _ = _compiled_flex()
        c = q.shape[-1]

        def heads_first(x: torch.Tensor) -> torch.Tensor:
            x = x[state.gather]
            if pad:
                x = F.pad(x, (0, pad - c))
            return x.transpose(0, 1).unsqueeze(0)  # (1, H, T_pad, C)

        out = flex(heads_first(q), heads_first(k), heads_first(v), block_mask=state.block_mask,
                   scale=inp.scale)
        return out[0, :, :, :c].transpose(0, 1)[state.inverse]

    def forward(self, inp: BenchInputs, state: FlexState, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        if self.pad_head_dim is not None:
            return self._call(inp, state, q, k, v, self.pad_head_dim)
        try:
            out = self._call(inp, state, q, k, v, 0)
        except torch.OutOfMemoryError:
            raise
        except Exception as exc:
            # Some torch versions compile only power-of-two head dims: retry once padded;
            # if that fails too, the original error is the one worth reporting.
            pad = 1 << (q.shape[-1] - 1).bit_length()
            try:
                out = self._call(inp, state, q, k, v, pad)
            except Exception:  # noqa: BLE001
                raise exc from None
            self.pad_head_dim = pad
            self.note = (f"head dim zero-padded {q.shape[-1]}->{pad} "
                         f"(native failed: {type(exc).__name__})")
            return out
        self.pad_head_dim = 0
        return out

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        n_blocks = -(-inp.n_tokens // FLEX_BLOCK)
        block_mask = 4 * 4 * n_blocks * (n_blocks + 1)  # kv and q indices, partial and full
        if pass_ == "grid":
            return block_mask + 32 * inp.n_tokens
        return block_mask + 16 * qkv_bytes(inp) + 16 * inp.n_tokens * inp.q.shape[1]


class FlexKVBlocks(FlexExact):
    """FlexAttention with the BlockMask built directly from the grid's offsets
    (``BlockMask.from_kv_blocks``): per 128-query block of sorted positions, the kv blocks
    that intersect the union of its queries' window ranges, and the same mask_mod. No
    (T, T) mask evaluation at all: the best a careful Flex user could do."""

    name = "flex_kv_blocks"

    def _block_mask(self, inp: BenchInputs, mask_mod: Callable[..., torch.Tensor],
                    t_pad: int) -> Any:
        from torch.nn.attention.flex_attention import BlockMask

        kv_num, kv_idx = kv_blocks_from_offsets(inp.grid, t_pad, FLEX_BLOCK)
        return BlockMask.from_kv_blocks(kv_num[None, None], kv_idx[None, None],
                                        BLOCK_SIZE=FLEX_BLOCK, mask_mod=mask_mod,
                                        seq_lengths=(t_pad, t_pad))


def kv_blocks_from_offsets(grid: Any, t_pad: int, block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Block sparsity of the window attention over sorted positions, from the offsets alone.

    A window row (f, v') of a query in column u covers the sorted range
    [offsets[(f, v', u - r)], offsets[(f, v', u + r) + 1]), split in two where it wraps past
    n_theta. Each range marks the kv blocks it intersects in its query's block row; a
    difference array and a cumulative sum give the union per row.

    Returns kv_num_blocks (n_blocks,) int32 and kv_indices (n_blocks, n_blocks) int32 (the
    used blocks first, ascending), n_blocks = t_pad / block.
    """
    r, nt, nh = radius(grid), grid.n_theta, grid.n_h
    device = grid.cell.device
    t = grid.cell.numel()
    n_blocks = t_pad // block
    cs = grid.cell[grid.order]  # sorted cells; invalid tokens (-1) sit at the end
    ok = cs >= 0
    f, v, u = cell_coords(cs.clamp_min(0), nt, nh)
    rows = v[:, None] + torch.arange(-r, r + 1, device=device)  # (T, K_W)
    row_ok = ok[:, None] & (rows >= 0) & (rows < nh)
    base = (f[:, None] * nh + rows.clamp(0, nh - 1)) * nt  # (T, K_W)
    # three column segments per row: the unwrapped part, the part wrapped below 0, above nt-1
    lo = torch.stack([(u - r).clamp_min(0), (u - r + nt).clamp(0, nt - 1), torch.zeros_like(u)], 1)
    hi = torch.stack([(u + r).clamp_max(nt - 1), torch.full_like(u, nt - 1),
                      (u + r - nt).clamp(0, nt - 1)], 1)
    seg_ok = torch.stack([torch.ones_like(ok), u - r < 0, u + r >= nt], 1)  # (T, 3)
    start = grid.offsets[base[:, :, None] + lo[:, None, :]]  # (T, K_W, 3)
    end = grid.offsets[base[:, :, None] + hi[:, None, :] + 1]
    use = row_ok[:, :, None] & seg_ok[:, None, :] & (end > start)
    qblock = (torch.arange(t, device=device) // block)[:, None, None]
    first = start // block
    last = (end - 1).clamp_min(0) // block + 1
    width = n_blocks + 1
    diff = torch.zeros(n_blocks * width, dtype=torch.float32, device=device)
    weight = use.to(torch.float32).flatten()
    diff.index_add_(0, (qblock * width + first).flatten(), weight)
    diff.index_add_(0, (qblock * width + last).flatten(), -weight)
    covered = diff.view(n_blocks, width)[:, :n_blocks].cumsum(1) > 0.5
    kv_num = covered.sum(1, dtype=torch.int32)
    kv_idx = torch.sort((~covered).to(torch.int32), dim=1, stable=True).indices.to(torch.int32)
    return kv_num, kv_idx
