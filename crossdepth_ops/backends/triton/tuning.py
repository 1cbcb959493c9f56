"""Launch layout and autotuning of the Triton attention kernels.

Two kinds of launch parameters:

- Fixed by a rule from the sizes (never tuned, because they change the rounding: the key
  block sets where the online softmax rescales, and the tile heights change how the dots are
  split): the strip of ``S`` cells a program takes, the row tile ``BLOCK_M`` and the key
  block ``BLOCK_N`` (:func:`strip_layout`). The same T, grid, window and C always give the
  same rule, so results are bit-identical run to run and process to process.
- Tuned: ``num_warps`` and ``num_stages`` (:class:`TritonConfig`), which schedule the same
  arithmetic differently (the GPU tests check every candidate gives the same bits). On the
  first eager call for a key (kernel, dtype, C, H, window, exclusion, layout) every candidate of
  :func:`candidate_configs` is timed and the fastest cached for the process; calls under
  torch.compile tracing, CUDA graph capture, fake tensors or Triton's CPU interpreter never
  time anything and take the cached entry, else :func:`default_config`.

Pinning, the documented way to fix a configuration (for benchmarks, or to skip tuning)::

    from crossdepth_ops.backends import triton as tb
    tb.pin_config("fwd", tb.TritonConfig(num_warps=4, num_stages=2))
    with tb.pinned_config("bwd_dkdv", tb.TritonConfig(num_warps=8, num_stages=1)):
        ...
    tb.set_autotune(False)  # unpinned kernels take default_config, no timing at all

Kernel names: "fwd", "bwd_dq", "bwd_dkdv".
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator

import torch

KERNEL_NAMES = ("fwd", "bwd_dq", "bwd_dkdv")
# Tokens a strip aims at (its mean occupancy S T / n_cells): one or two 16-row query tiles.
STRIP_TARGET_TOKENS = 16
STRIP_CELLS = (32, 16, 8, 4, 2)


@dataclasses.dataclass(frozen=True)
class TritonConfig:
    """Tuned launch parameters of one kernel: warps per program, software-pipeline stages."""

    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self) -> None:
        if self.num_warps not in (1, 2, 4, 8):
            raise ValueError(f"num_warps: expected 1, 2, 4 or 8, got {self.num_warps!r}")
        if not isinstance(self.num_stages, int) or not 1 <= self.num_stages <= 4:
            raise ValueError(f"num_stages: expected 1..4, got {self.num_stages!r}")


@dataclasses.dataclass(frozen=True)
class StripLayout:
    """Cells per strip S, strips per grid row, programs along axis 0, the row tile BLOCK_M
    (queries of the forward and the dQ pass, keys of the dK/dV pass), the key (query) block
    BLOCK_N of the window and the padded head dim BLOCK_C."""

    strip: int
    strips_per_row: int
    n_strips: int
    block_m: int
    block_n: int
    block_c: int


def block_c_of(head_dim: int) -> int:
    """The padded head dim: the next power of two, at least 16 (tl.dot's smallest K)."""
    return max(16, 1 << max(0, head_dim - 1).bit_length())


def strip_layout(n_tokens: int, n_cells: int, n_theta: int, n_h: int, window: int,
                 head_dim: int) -> StripLayout:
    """The size rule for S, BLOCK_M and BLOCK_N (host integers only, no device read).

    S is the largest of 32, 16, 8, 4, 2 whose strips hold at most STRIP_TARGET_TOKENS tokens
    on average, else 1, and at most n_theta - 2r (a strip window must not meet itself around
    the cylinder). BLOCK_M is 16, or 32 where a strip holds more than 16 tokens on average
    (S T / n_cells): taller tiles spill registers (64 x 64 x 64 bf16 tiles take 255 registers
    a thread on sm_90) and would switch sm_90 to warp-group MMA. BLOCK_N is the smallest of
    16, 32, 64 that holds a strip window's expected keys (T / n_cells (S + 2r) rows, rows the
    window rows inside the grid at most), at most 32 for C > 128 (registers).
    """
    r = (window - 1) // 2
    strip = 1
    for s in STRIP_CELLS:
        if n_tokens * s <= STRIP_TARGET_TOKENS * n_cells:
            strip = s
            break
    while strip > 1 and strip + 2 * r > n_theta:
        strip -= 1
    strips_per_row = -(-n_theta // strip)
    # expected keys of a strip window, times n_cells
    window_keys = n_tokens * min(strip + 2 * r, n_theta) * min(window, n_h)
    block_n = _block_of(window_keys, n_cells)
    block_m = min(_block_of(n_tokens * strip, n_cells), 32)
    block_c = block_c_of(head_dim)
    if block_c > 128:
        block_n = min(block_n, 32)
    return StripLayout(strip, strips_per_row, n_cells // n_theta * strips_per_row, block_m,
                       block_n, block_c)


def _block_of(total: int, n_cells: int) -> int:
    """The smallest of 16, 32, 64 holding total / n_cells (a mean count per strip or row)."""
    return 16 if total <= 16 * n_cells else 32 if total <= 32 * n_cells else 64


def candidate_configs(kernel: str, layout: StripLayout) -> list[TritonConfig]:
    """The small tuning space: 2 warps and 1 stage, 4 warps and 1 to 3 stages, 8 warps and 2.
    Every dot has BLOCK_M <= 32 rows, so no candidate takes sm_90's warp-group MMA (it needs
    64 rows): all take the same mma.sync products in the same order, the same bits."""
    return [TritonConfig(2, 1), TritonConfig(4, 1), TritonConfig(4, 2), TritonConfig(4, 3),
            TritonConfig(8, 2)]


def default_config(kernel: str, layout: StripLayout) -> TritonConfig:
    """What an untuned call takes: 4 warps, 2 stages."""
    return TritonConfig(4, 2)


_PINNED: dict[str, TritonConfig] = {}
_CACHE: dict[tuple, TritonConfig] = {}
_STATE = {"autotune": True}


def _check_kernel(kernel: str) -> None:
    if kernel not in KERNEL_NAMES:
        raise ValueError(f"kernel: expected one of {KERNEL_NAMES}, got {kernel!r}")


def pin_config(kernel: str, config: TritonConfig | None) -> None:
    """Use ``config`` for every launch of ``kernel`` ("fwd", "bwd_dq", "bwd_dkdv") from now on;
    None removes the pin (tuning, or the default, again)."""
    _check_kernel(kernel)
    if config is None:
        _PINNED.pop(kernel, None)
    elif not isinstance(config, TritonConfig):
        raise TypeError(f"config: expected a TritonConfig or None, got {type(config).__name__}")
    else:
        _PINNED[kernel] = config


@contextlib.contextmanager
def pinned_config(kernel: str, config: TritonConfig) -> Iterator[None]:
    """pin_config for the duration of a ``with`` block (the previous pin is restored)."""
    _check_kernel(kernel)
    previous = _PINNED.get(kernel)
    pin_config(kernel, config)
    try:
        yield
    finally:
        pin_config(kernel, previous)


def set_autotune(enabled: bool) -> None:
    """Turn timing of candidate configs on (the default) or off (default_config instead)."""
    _STATE["autotune"] = bool(enabled)


def tuned_configs() -> dict[tuple, TritonConfig]:
    """A copy of the process's tuning cache: key -> chosen config."""
    return dict(_CACHE)


def clear_tuning_cache() -> None:
    """Forget every tuned choice (the next eager call per key times the candidates again)."""
    _CACHE.clear()


def occupancy_bucket(n_tokens: int, n_cells: int) -> int:
    """ceil(log2(T / n_cells)) clamped to [-8, 8], by integer comparisons only (they trace
    as guards where T is symbolic)."""
    for b in range(-8, 8):
        if n_tokens * 256 <= n_cells * 2 ** (8 + b):
            return b
    return 8


def _may_time(tensors: tuple[torch.Tensor, ...]) -> bool:
    """Timing needs real CUDA tensors, eager execution and no stream capture."""
    if torch.compiler.is_compiling():
        return False
    if not tensors or not all(type(t) is torch.Tensor and t.is_cuda for t in tensors):
        return False
    return not torch.cuda.is_current_stream_capturing()


def choose_config(kernel: str, key: tuple, layout: StripLayout,
                  tensors: tuple[torch.Tensor, ...],
                  launch: Callable[[TritonConfig], None]) -> TritonConfig:
    """The config for one launch: the pin, else the cached choice, else (where timing is
    allowed and autotune is on) the fastest candidate, cached; else default_config."""
    if kernel in _PINNED:
        return _PINNED[kernel]
    full_key = (kernel, *key)
    if full_key in _CACHE:
        return _CACHE[full_key]
    if not (_STATE["autotune"] and _may_time(tensors)):
        return default_config(kernel, layout)
    from triton.testing import do_bench

    best, best_ms = None, float("inf")
    for config in candidate_configs(kernel, layout):
        ms = do_bench(lambda config=config: launch(config), warmup=3, rep=10)
        if ms < best_ms:
            best, best_ms = config, ms
    _CACHE[full_key] = best
    return best
