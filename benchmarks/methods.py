"""The methods the report compares: crossdepth_ops (one per registered backend) and the
attention a user would pick instead (dense SDPA, masked SDPA, the padded gather; the
FlexAttention methods are in ``benchmarks.flex``).

Every method works on the same packed tokens: q, k, v (T, H, C) of one dtype, and the same
``CylinderGrid`` (docs/spec.md sections 1-4). The exact methods compute docs/spec.md's
windowed attention; dense SDPA attends to every token of the frame and is the speed
reference.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

import crossdepth_ops as cdo
from benchmarks.inputs import (
    BenchInputs,
    frame_blocks,
    radius,
    window_cells,
    window_rule,
    window_tables,
)

PASSES = ("grid", "fwd", "fwd+bwd", "pipeline")

class Method:
    """One way of computing attention over the benchmark tokens.

    ``prepare(inp)`` builds what the method needs from the grid (the library's own grid
    build, a BlockMask, a dense mask, a gather index) and is timed as the "grid" pass when
    ``has_prepare``; ``forward(inp, state, q, k, v) -> out (T, H, C)`` is timed as "fwd" and,
    with autograd.grad, as "fwd+bwd". ``exact`` methods compute docs/spec.md's windowed
    attention and are checked against the report's independent reference
    (``benchmarks.reference``). ``has_pipeline`` adds the "pipeline" pass (prepare + fwd+bwd
    in one call; for ours and Flex, whose preparation a user pays every frame).
    ``cost(inp)`` is a size measure the report uses to extrapolate run times from a smaller
    config.
    """

    name: str = ""
    exact: bool = True
    has_prepare: bool = True
    has_pipeline: bool = False
    note: str = ""

    def unavailable_reason(self, device: torch.device, dtype: torch.dtype) -> str | None:
        return None

    def prepare(self, inp: BenchInputs) -> Any:
        return None

    def shared_state(self, inp: BenchInputs) -> Any:
        """The state the "fwd" and "fwd+bwd" passes use (prepared once, untimed)."""
        return self.prepare(inp) if self.has_prepare else None

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        return 12 * qkv_bytes(inp)

    def cost(self, inp: BenchInputs) -> float:
        return inp.stats.pairs + inp.n_tokens


def qkv_bytes(inp: BenchInputs) -> int:
    """Bytes of one (T, H, C) tensor."""
    return inp.q.numel() * inp.q.element_size()


def run_pass(method: Method, inp: BenchInputs, pass_: str, state: Any = None
             ) -> Callable[[], Any]:
    """The callable timed for ``pass_``; it returns the pass' outputs (out for "fwd",
    (out, dq, dk, dv) for "fwd+bwd" and "pipeline", the prepared state for "grid")."""
    if pass_ == "grid":
        return lambda: method.prepare(inp)
    if pass_ == "fwd":
        def fwd() -> torch.Tensor:
            with torch.no_grad():
                return method.forward(inp, state, inp.q, inp.k, inp.v)
        return fwd
    leaves = [t.detach().requires_grad_() for t in (inp.q, inp.k, inp.v)]

    def fwd_bwd(st: Any = state) -> tuple[torch.Tensor, ...]:
        out = method.forward(inp, st, *leaves)
        grads = torch.autograd.grad(out, leaves, inp.grad_out)
        return (out.detach(), *grads)

    if pass_ == "fwd+bwd":
        return fwd_bwd
    if pass_ == "pipeline":
        return lambda: fwd_bwd(method.prepare(inp))
    raise ValueError(f"pass_: expected one of {PASSES}, got {pass_!r}")


class Ours(Method):
    """crossdepth_ops with one backend: grid = ``cdo.build_grid`` (bin + sort), attention =
    ``cdo.windowed_attention`` on the shared grid."""

    has_pipeline = True

    def __init__(self, backend: str) -> None:
        self.backend = backend
        self.name = f"ours[{backend}]"

    def unavailable_reason(self, device: torch.device, dtype: torch.dtype) -> str | None:
        from crossdepth_ops.ops import registry

        reason = registry.backend_unavailable_reason(self.backend, device)
        if reason is None and device.type != "cuda" and dtype in (torch.float16, torch.bfloat16):
            reason = "docs/spec.md: float16/bfloat16 attention only on CUDA"
        return reason

    def prepare(self, inp: BenchInputs) -> Any:
        return cdo.build_grid(inp.points, inp.image_id, frame_id=inp.frame_id,
                              n_frames=inp.n_frames, backend=self.backend)

    def shared_state(self, inp: BenchInputs) -> Any:
        return None  # attention runs on inp.grid, the grid every method shares

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        grid = inp.grid if state is None else state
        return cdo.windowed_attention(q, k, v, grid, backend=self.backend)

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        return 10 * qkv_bytes(inp) + 64 * inp.n_tokens


def _frames_view(x: torch.Tensor, n_blocks: int) -> torch.Tensor:
    """(T, H, C) -> (F, H, T/F, C) view for SDPA."""
    t, h, c = x.shape
    return x.view(n_blocks, t // n_blocks, h, c).transpose(1, 2)


def _from_frames(x: torch.Tensor) -> torch.Tensor:
    """(F, H, T/F, C) -> (T, H, C)."""
    f, h, tf, c = x.shape
    return x.transpose(1, 2).reshape(f * tf, h, c)


def _sdpa_backends(device: torch.device, dtype: torch.dtype, masked: bool) -> list[Any] | None:
    """The SDPA kernels to allow, or None for PyTorch's own choice. Dense half precision on
    CUDA is pinned to flash (the usual dense baseline); the masked variant to the
    memory-efficient kernel, the only CUDA kernel that takes an arbitrary boolean mask."""
    if device.type != "cuda":
        return None
    from torch.nn.attention import SDPBackend

    if masked:
        return [SDPBackend.EFFICIENT_ATTENTION]
    if dtype in (torch.float16, torch.bfloat16):
        return [SDPBackend.FLASH_ATTENTION]
    return None


def _sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, backends: list[Any] | None,
          **kwargs: Any) -> torch.Tensor:
    if backends is None:
        return F.scaled_dot_product_attention(q, k, v, **kwargs)
    from torch.nn.attention import sdpa_kernel

    with sdpa_kernel(backends):
        return F.scaled_dot_product_attention(q, k, v, **kwargs)


class DenseSDPA(Method):
    """``F.scaled_dot_product_attention`` over all tokens of each frame (unconstrained, the
    SurroundDepth-style baseline; frames of a batch are SDPA's batch dimension)."""

    name = "sdpa_dense"
    exact = False
    has_prepare = False
    pin_flash = True  # fp16/bf16 on CUDA: the flash kernel (else PyTorch's own choice)

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        nb = inp.cache.setdefault("frame_blocks", frame_blocks(inp))
        backends = _sdpa_backends(inp.device, q.dtype, masked=False) if self.pin_flash else None
        out = _sdpa(_frames_view(q, nb), _frames_view(k, nb), _frames_view(v, nb), backends)
        return _from_frames(out)

    def cost(self, inp: BenchInputs) -> float:
        nb = frame_blocks(inp)
        return nb * (inp.n_tokens / nb) ** 2


class DenseSDPAAuto(DenseSDPA):
    """Dense SDPA with PyTorch's own kernel choice (CUDA only: on the CPU it is the same call
    as ``sdpa_dense``). At small head dims it can beat the flash kernel ``sdpa_dense`` is
    pinned to, so the report's "x dense" ratios take the faster of the two."""

    name = "sdpa_dense_auto"
    pin_flash = False

    def unavailable_reason(self, device: torch.device, dtype: torch.dtype) -> str | None:
        if device.type != "cuda":
            return "the same call as sdpa_dense off CUDA"
        return None


# Elements of one masked SDPA call's mask: larger masks are split by query rows, because past
# 2^32 elements (the 4x rig in one frame) CUDA's memory-efficient kernel returns wrong rows,
# as from a 32-bit offset into the mask.
MASK_CHUNK = (1 << 31) - 1


class MaskedSDPA(Method):
    """SDPA with the exact (F, 1, T/F, T/F) boolean window mask: the same outputs as ours.
    Queries without candidates get their own key unmasked (so no row is fully masked, which
    would give NaN) and their output zeroed afterwards, as docs/spec.md defines. Masks above
    ``MASK_CHUNK`` elements are split by query rows into several SDPA calls (rows are
    independent, so the result is the same)."""

    name = "sdpa_masked"

    def prepare(self, inp: BenchInputs) -> tuple[list[torch.Tensor], torch.Tensor]:
        """([(F, 1, rows_i, T/F) bool masks, query rows in order], has (T,) bool)."""
        grid = inp.grid
        nb = frame_blocks(inp)
        tf = inp.n_tokens // nb
        tab = window_tables(grid)
        r = radius(grid)
        keys = torch.arange(tf, device=inp.device)
        has = inp.counts > 0
        lonely = ~has.view(nb, tf)
        span = max(1, MASK_CHUNK // (nb * tf))
        step = max(1, (1 << 24) // tf)  # bound the (rows, tf) temporaries to ~16M entries
        masks = []
        for a in range(0, tf, span):
            mask = torch.empty(nb, 1, min(span, tf - a), tf, dtype=torch.bool,
                               device=inp.device)
            for b in range(nb):
                for i0 in range(a, a + mask.shape[2], step):
                    i1 = min(i0 + step, a + mask.shape[2])
                    mask[b, 0, i0 - a:i1 - a] = window_rule(
                        tab, keys[i0:i1, None] + b * tf, keys[None, :] + b * tf, r,
                        grid.n_theta, grid.exclude_same_image)
            rows = keys[a:a + mask.shape[2]]
            mask[:, 0, rows - a, rows] |= lonely[:, rows]
            masks.append(mask)
        return masks, has

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        masks, has = state
        nb = masks[0].shape[0]
        backends = _sdpa_backends(inp.device, q.dtype, masked=True)
        qf, kf, vf = (_frames_view(x, nb) for x in (q, k, v))
        outs, a = [], 0
        for mask in masks:
            b = a + mask.shape[2]
            outs.append(_sdpa(qf[:, :, a:b], kf, vf, backends, attn_mask=mask))
            a = b
        out = torch.cat(outs, dim=2)
        return torch.where(has[:, None, None], _from_frames(out), 0)

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        nb = frame_blocks(inp)
        n_mask = nb * (inp.n_tokens // nb) ** 2
        # the bool mask, plus the additive float mask SDPA converts it to, plus slack
        need = n_mask * (1 + inp.q.element_size()) + 12 * qkv_bytes(inp)
        if pass_ == "grid":
            need = n_mask + 8 * (1 << 24) * 8
        return int(1.1 * need)

    def cost(self, inp: BenchInputs) -> float:
        nb = frame_blocks(inp)
        return nb * (inp.n_tokens / nb) ** 2


class PaddedGather(Method):
    """The paper's formulation in plain torch: every query gathers M = K_W^2 * K_max key and
    value slots (its window cells, each padded to K_max), (H, T, M, C), with a mask for the
    padding, other-image rule and invalid tokens; softmax over M in float32."""

    name = "padded_gather"

    def _slots(self, inp: BenchInputs) -> int:
        grid = inp.grid
        r = radius(grid)
        n_d = min(r, grid.n_theta - r - 1) + r + 1
        return grid.window * n_d * max(inp.stats.k_max, 1)

    def prepare(self, inp: BenchInputs) -> tuple[torch.Tensor, torch.Tensor]:
        grid = inp.grid
        k_max = max(int(grid.max_occupancy), 1)  # M is a shape: one host read, inherent here
        wc = window_cells(grid)  # (T, n_win)
        inside = wc >= 0
        wcc = wc.clamp_min(0)
        start = grid.offsets[wcc]
        count = grid.offsets[wcc + 1] - start
        slot = torch.arange(k_max, device=wc.device)
        pos = start[:, :, None] + slot  # (T, n_win, K_max) sorted positions
        keep = inside[:, :, None] & (slot < count[:, :, None])
        token = grid.order[pos.clamp_max(grid.order.numel() - 1)]
        if grid.exclude_same_image:
            keep = keep & (grid.image_id[token] != grid.image_id[:, None, None])
        t = wc.shape[0]
        return token.reshape(t, -1), keep.reshape(t, -1)

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        token, keep = state
        # Gather heads-first, (H, T, M, C), so both products are plain batched matmuls.
        kg, vg = k.transpose(0, 1)[:, token], v.transpose(0, 1)[:, token]
        scores = (q.transpose(0, 1)[:, :, None, :] @ kg.transpose(-1, -2)).squeeze(-2)
        scores = scores.float() * inp.scale  # (H, T, M)
        # finfo.min instead of -inf: rows without any slot stay finite; `* keep` zeros them.
        scores = scores.masked_fill(~keep, torch.finfo(torch.float32).min)
        p = torch.softmax(scores, dim=-1) * keep
        return (p[:, :, None, :].to(v.dtype) @ vg).squeeze(-2).transpose(0, 1)

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        t, h, c = inp.q.shape
        m = self._slots(inp)
        gathered = t * m * h * c * inp.q.element_size()
        scores = t * h * m * (4 * 3 + inp.q.element_size())
        index = t * m * (8 * 4 + 1)
        if pass_ == "grid":
            return index
        if pass_ == "fwd":
            return 2 * gathered + scores + index
        return 4 * gathered + 2 * scores + index

    def cost(self, inp: BenchInputs) -> float:
        return inp.n_tokens * self._slots(inp)


def methods_for(device: torch.device) -> list[Method]:
    """Every method of the report, ours first (one per registered backend)."""
    from benchmarks.flex import FlexExact, FlexKVBlocks
    from crossdepth_ops.ops import registry

    ours: list[Method] = [Ours(name) for name in registry.BACKENDS]
    return [*ours, DenseSDPA(), DenseSDPAAuto(), MaskedSDPA(), FlexExact(), FlexKVBlocks(),
            PaddedGather()]
