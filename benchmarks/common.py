"""Shared machinery of the benchmarks: inputs, window statistics, timing, memory, machine
info, and the baseline methods the report compares crossdepth_ops against.

Every method works on the same packed tokens: q, k, v (T, H, C) of one dtype, and the same
``CylinderGrid`` (SPEC.md sections 1-4). The exact methods compute SPEC.md's windowed
attention; dense SDPA attends to every token of the frame and is the speed reference.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import gc
import math
import os
import platform
import re
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

import crossdepth_ops as cdo
from crossdepth_ops import rigs
from crossdepth_ops.backends.torch_ref.window import window_cells as reference_window_cells

HEADS = 8
HEAD_DIM = 48
FLEX_BLOCK = 128
CONFIG_NAMES = ("paper", "2x", "4x", "1M", "paper_b4")
PASSES = ("grid", "fwd", "fwd+bwd", "pipeline")
DTYPES = {
    "fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16, "fp64": torch.float64,
}


# --------------------------------------------------------------------------- configs, inputs


def parse_config(name: str) -> tuple[str, int]:
    """``"paper"`` -> ("paper", 1); ``"paper_b4"`` -> ("paper", 4): a rig size of
    ``rigs.CONFIGS`` and a number of frames."""
    base, sep, frames = name.partition("_b")
    if base not in rigs.CONFIGS or (sep and not frames.isdigit()) or (sep and int(frames) < 1):
        raise ValueError(
            f"config: expected one of {sorted(rigs.CONFIGS)} optionally followed by _b<frames> "
            f"(e.g. paper_b4), got {name!r}"
        )
    return base, int(frames) if sep else 1


def parse_dtype(name: str) -> torch.dtype:
    """``"bf16"`` -> torch.bfloat16 etc. (keys of ``DTYPES``)."""
    if name not in DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def dtype_name(dtype: torch.dtype) -> str:
    return next(k for k, v in DTYPES.items() if v == dtype)


@dataclass
class WindowStats:
    """Size of the attention problem of a grid (SPEC.md section 5 asks for these next to
    every timing). ``mean_candidates`` averages over all T tokens, valid or not."""

    n_tokens: int
    n_valid: int
    pairs: int
    mean_candidates: float
    max_candidates: int
    k_max: int
    frac_empty: float

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class BenchInputs:
    """One benchmark problem.

    points (T, 3) float32, image_id / frame_id (T,) int64: packed rig tokens (frame-major);
    grid: the CylinderGrid every method uses; q, k, v, grad_out (T, H, C) ``dtype``, seeded
    standard normal; counts (T,) int64 candidates per token.
    """

    config: str
    n_frames: int
    device: torch.device
    dtype: torch.dtype
    points: torch.Tensor
    image_id: torch.Tensor
    frame_id: torch.Tensor
    grid: Any
    q: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    grad_out: torch.Tensor
    counts: torch.Tensor
    stats: WindowStats
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def n_tokens(self) -> int:
        return self.q.shape[0]

    @property
    def scale(self) -> float:
        return self.q.shape[-1] ** -0.5


def make_inputs(
    config: str,
    device: torch.device | str,
    dtype: torch.dtype,
    *,
    heads: int = HEADS,
    head_dim: int = HEAD_DIM,
    seed: int = 0,
    grid_backend: str = "auto",
) -> BenchInputs:
    """Build the rig of ``config`` (e.g. "paper", "paper_b4"), its grid and random q, k, v.

    The rig comes from ``crossdepth_ops.rigs.make_rig`` with the SPEC.md defaults
    (n_theta=360, n_h=128, window=5). q, k, v and grad_out are drawn on the device from a
    generator seeded with ``seed``, so every method and every run sees the same values.
    """
    device = torch.device(device)
    base, n_frames = parse_config(config)
    rig = rigs.make_rig(base, n_frames=n_frames, seed=seed).to(device)
    points, image_id, frame_id = rig.packed()
    grid = cdo.build_grid(
        points, image_id, frame_id=frame_id, n_frames=n_frames, backend=grid_backend
    )
    t = points.shape[0]
    gen = torch.Generator(device=device).manual_seed(seed)
    shape = (t, heads, head_dim)
    q, k, v, grad_out = (
        torch.randn(shape, generator=gen, device=device, dtype=torch.float32).to(dtype)
        for _ in range(4)
    )
    counts = candidate_counts(grid)
    return BenchInputs(
        config=config, n_frames=n_frames, device=device, dtype=dtype, points=points,
        image_id=image_id, frame_id=frame_id, grid=grid, q=q, k=k, v=v, grad_out=grad_out,
        counts=counts, stats=window_stats(grid, counts),
    )


# --------------------------------------------------------------------------- window geometry


def _radius(grid: Any) -> int:
    return (grid.window - 1) // 2


def _cell_coords(cell: torch.Tensor, n_theta: int, n_h: int) -> tuple[torch.Tensor, ...]:
    """cell (...,) int64 >= 0 -> frame f, row v, column u (each (...,) int64)."""
    return cell // (n_h * n_theta), (cell // n_theta) % n_h, cell % n_theta


def window_cells(grid: Any) -> torch.Tensor:
    """(T, K_W * n_d) int64: the window cells of each token in canonical order, -1 for rows
    past the grid edge and for invalid tokens (the torch reference's window_cells)."""
    return reference_window_cells(grid.cell, grid.n_theta, grid.n_h, grid.window)


def candidate_counts(grid: Any) -> torch.Tensor:
    """(T,) int64: the number of candidates of each token (SPEC.md section 3), counted from
    the cell occupancies without building the neighbour lists (which at 1M tokens would be
    billions of entries)."""
    cell, image = grid.cell, grid.image_id
    ok = cell >= 0
    n_images = int(image.max()) + 1 if image.numel() else 1
    per_cell = grid.offsets.diff()
    wc = window_cells(grid)
    inside = wc >= 0
    wcc = wc.clamp_min(0)
    total = torch.where(inside, per_cell[wcc], 0).sum(1)
    if grid.exclude_same_image:
        # Subtract the query's own image in each window cell: occupancy per (cell, image).
        key = torch.where(ok, cell * n_images + image, 0)
        per_cell_image = torch.zeros(per_cell.numel() * n_images, dtype=torch.int64,
                                     device=cell.device)
        per_cell_image.index_add_(0, key, ok.to(torch.int64))
        same = per_cell_image[wcc * n_images + image[:, None]]
        total = total - torch.where(inside, same, 0).sum(1)
    return total


def window_stats(grid: Any, counts: torch.Tensor | None = None) -> WindowStats:
    """Pairs, mean/max candidates per token, K_max and the fraction of tokens without any
    candidate (host reads; benchmarks only)."""
    counts = candidate_counts(grid) if counts is None else counts
    t = counts.numel()
    pairs = int(counts.sum())
    return WindowStats(
        n_tokens=t,
        n_valid=int((grid.cell >= 0).sum()),
        pairs=pairs,
        mean_candidates=pairs / max(t, 1),
        max_candidates=int(counts.max()) if t else 0,
        k_max=int(grid.max_occupancy),
        frac_empty=float((counts == 0).double().mean()) if t else 0.0,
    )


@dataclass
class WindowTables:
    """Per-token quantities the exact window rule compares, (T,) each, in some token order.

    row: frame and grid row folded into one int32, f * (n_h + 2r + 1) + v; the gap of 2r + 1
    between frames makes |row_a - row_b| <= r imply "same frame", so the rule needs no frame
    comparison. u: grid column (int32). image: image id (int32). valid: cell >= 0.
    """

    row: torch.Tensor
    u: torch.Tensor
    image: torch.Tensor
    valid: torch.Tensor


def window_tables(grid: Any, index: torch.Tensor | None = None) -> WindowTables:
    """Tables of the tokens ``index`` (default: all tokens in token order). Entries of
    ``index`` equal to -1 are padding: invalid."""
    r = _radius(grid)
    if index is None:
        cell, image = grid.cell, grid.image_id
    else:
        cell = torch.where(index >= 0, grid.cell[index.clamp_min(0)], -1)
        image = grid.image_id[index.clamp_min(0)]
    f, v, u = _cell_coords(cell.clamp_min(0), grid.n_theta, grid.n_h)
    return WindowTables(
        row=(f * (grid.n_h + 2 * r + 1) + v).to(torch.int32),
        u=u.to(torch.int32),
        image=image.to(torch.int32),
        valid=cell >= 0,
    )


def window_rule(
    tab: WindowTables, qi: torch.Tensor, ki: torch.Tensor, r: int, n_theta: int,
    exclude_same_image: bool,
) -> torch.Tensor:
    """Bool tensor (broadcast of qi, ki): is token ``ki`` a candidate of query ``qi``?
    SPEC.md section 3 as a pairwise rule: both valid, same frame, |dv| <= r, circular
    |du| <= r, and different images when ``exclude_same_image``. Used as FlexAttention's
    mask_mod and to build the dense boolean mask."""
    du = (tab.u[qi] - tab.u[ki]).abs()
    keep = tab.valid[qi] & tab.valid[ki]
    keep = keep & ((tab.row[qi] - tab.row[ki]).abs() <= r)
    keep = keep & (torch.minimum(du, n_theta - du) <= r)
    if exclude_same_image:
        keep = keep & (tab.image[qi] != tab.image[ki])
    return keep


def frame_blocks(inp: BenchInputs) -> int:
    """Number of equal, contiguous frame blocks of the packed tokens (the rigs pack frame-major
    with the same token count per frame); 1 when the tokens are not laid out that way."""
    t, nf = inp.n_tokens, inp.n_frames
    if nf <= 1 or t % nf:
        return 1
    expected = torch.arange(t, device=inp.device) // (t // nf)
    return nf if bool((inp.frame_id == expected).all()) else 1


# --------------------------------------------------------------------------- device helpers


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _proc_status_kib(key: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            match = re.search(rf"^{key}:\s+(\d+)\s+kB", fh.read(), re.MULTILINE)
    except OSError:
        return None
    return int(match.group(1)) if match else None


def _reset_rss_peak() -> bool:
    """Reset the kernel's RSS high-water mark (VmHWM) to the current RSS (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return False
    return True


@functools.cache
def _libc() -> Any:
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def _release_host_memory() -> None:
    """Return freed heap pages to the OS so the next RSS reading starts from what is live."""
    gc.collect()
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def measure_peak_extra(fn: Callable[[], Any], device: torch.device) -> tuple[int, Any]:
    """Run ``fn`` once and return (peak extra bytes, fn's result).

    CUDA: torch.cuda.max_memory_allocated after reset_peak_memory_stats, minus what was
    allocated before the call (the inputs). CPU: the increase of the process' resident set
    (VmHWM after resetting it, minus VmRSS before); where /proc is unavailable, the growth of
    ru_maxrss (which only sees new high-water marks, so it under-reports).
    """
    if device.type == "cuda":
        gc.collect()
        synchronize(device)
        before = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        result = fn()
        synchronize(device)
        return torch.cuda.max_memory_allocated(device) - before, result
    _release_host_memory()
    rss = _proc_status_kib("VmRSS")
    if rss is not None and _reset_rss_peak():
        result = fn()
        peak = _proc_status_kib("VmHWM") or rss
        return max(peak - rss, 0) * 1024, result
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result = fn()
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before, 0) * 1024, result


def available_memory(device: torch.device) -> int:
    """Bytes a benchmark may still allocate: free GPU memory plus what torch's caching
    allocator holds unused; on CPU, MemAvailable (the CPU is shared, so only 60% of it)."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        cached = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(0.92 * (free + cached))
    try:
        with open("/proc/meminfo") as fh:
            match = re.search(r"^MemAvailable:\s+(\d+)\s+kB", fh.read(), re.MULTILINE)
        if match:
            return int(0.6 * int(match.group(1)) * 1024)
    except OSError:
        pass
    return int(0.6 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


@dataclass
class Timing:
    """Seconds per call: ``times`` of the timed repeats, ``first_call`` the first warm-up call
    (compilation, autotuning and allocation included)."""

    times: list[float]
    first_call: float

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def maximum(self) -> float:
        return max(self.times)


def time_callable(
    fn: Callable[[], Any], device: torch.device, *, repeats: int, warmup: int,
    max_total_s: float | None = None, first_call: float | None = None,
    min_total_s: float = 0.0, max_repeats: int = 200,
) -> Timing:
    """Median-able timings of ``fn``: ``warmup`` untimed calls (after the second, the rest are
    dropped once a call takes over a second: by then compilation and caches are settled),
    then ``repeats`` timed ones, more (up to ``max_repeats``) where ``repeats`` calls would
    take less than ``min_total_s`` (like ``timeit``'s autorange: a fast call gets enough
    samples for a stable median), fewer where they would exceed ``max_total_s`` (at least
    one). ``first_call``: the time of a call the caller already made (then ``warmup`` may be
    0). CUDA: CUDA events around each call, read after one final synchronisation; CPU:
    perf_counter."""
    per_call = first_call
    for i in range(warmup):
        if i >= 2 and per_call is not None and per_call > 1.0:
            break
        per_call = timed_once(fn, device)
        first_call = per_call if first_call is None else first_call
    if first_call is None or per_call is None:
        raise ValueError("time_callable: warmup must be >= 1 when first_call is not given")
    if min_total_s > 0:
        repeats = max(repeats, min(max_repeats, math.ceil(min_total_s / max(per_call, 1e-9))))
    if max_total_s is not None:
        repeats = max(1, min(repeats, int(max_total_s / max(per_call, 1e-9))))
    if device.type == "cuda":
        events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True))
                  for _ in range(repeats)]
        for start, end in events:
            start.record()
            fn()
            end.record()
        synchronize(device)
        times = [start.elapsed_time(end) / 1e3 for start, end in events]
    else:
        times = [timed_once(fn, device) for _ in range(repeats)]
    return Timing(times=times, first_call=first_call)


def timed_once(fn: Callable[[], Any], device: torch.device) -> float:
    """Seconds of one call of ``fn`` from an idle device to its completion (synchronised
    before and after, perf_counter)."""
    synchronize(device)
    start = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - start


def measure_copy_bandwidth(device: torch.device, nbytes: int | None = None) -> float:
    """Device-memory copy bandwidth in bytes/s (read + write counted) of a large tensor
    copy (1 GiB on CUDA, 256 MiB on CPU), median of 10."""
    nbytes = nbytes or (1 << 30 if device.type == "cuda" else 1 << 28)
    src = torch.empty(nbytes, dtype=torch.uint8, device=device).fill_(1)
    dst = torch.empty_like(src)
    timing = time_callable(lambda: dst.copy_(src), device, repeats=10, warmup=2)
    return 2 * nbytes / timing.median


def measure_matmul_rate(device: torch.device, dtype: torch.dtype, n: int | None = None) -> float:
    """Dense matmul rate in FLOP/s of an n x n x n product (8192 on CUDA, 2048 on CPU)."""
    n = n or (8192 if device.type == "cuda" else 2048)
    gen = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(n, n, device=device, generator=gen).to(dtype)
    b = torch.randn(n, n, device=device, generator=gen).to(dtype)
    timing = time_callable(lambda: a @ b, device, repeats=5 if device.type == "cpu" else 20,
                           warmup=2)
    return 2 * n**3 / timing.median


def machine_info(device: torch.device | str | None = None) -> dict[str, Any]:
    """Card, torch, CUDA, CPU and library versions for the results JSON."""
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    info: dict[str, Any] = {
        "device": device.type,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "crossdepth_ops": getattr(cdo, "__version__", None),
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(
            card=props.name,
            capability=f"{props.major}.{props.minor}",
            gpu_memory_bytes=props.total_memory,
            sm_count=props.multi_processor_count,
            cudnn=torch.backends.cudnn.version(),
        )
    else:
        info["card"] = info["cpu"]
    return info


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as fh:
            match = re.search(r"^model name\s*:\s*(.+)$", fh.read(), re.MULTILINE)
        if match:
            return match.group(1).strip()
    return platform.processor() or "unknown cpu"


def backend_status(device: torch.device) -> dict[str, str | None]:
    """Each backend of ``crossdepth_ops.ops.registry.BACKENDS`` -> None when usable on
    ``device``, else the registry's reason."""
    from crossdepth_ops.ops import registry

    return {name: registry.backend_unavailable_reason(name, device) for name in registry.BACKENDS}


# --------------------------------------------------------------------------- methods


def rel_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """Relative Frobenius difference ||a - b|| / ||b|| in float32 (0 when both are 0)."""
    a32, b32 = a.float(), b.float()
    den = float(torch.linalg.vector_norm(b32))
    num = float(torch.linalg.vector_norm(a32 - b32))
    return num / den if den > 0 else (0.0 if num == 0 else math.inf)


def fmt_bytes(n: float | None) -> str:
    if n is None:
        return ""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


class Method:
    """One way of computing attention over the benchmark tokens.

    ``prepare(inp)`` builds what the method needs from the grid (the library's own grid
    build, a BlockMask, a dense mask, a gather index) and is timed as the "grid" pass when
    ``has_prepare``; ``forward(inp, state, q, k, v) -> out (T, H, C)`` is timed as "fwd" and,
    with autograd.grad, as "fwd+bwd". ``exact`` methods compute SPEC.md's windowed attention
    and are checked against each other. ``has_pipeline`` adds the "pipeline" pass (prepare +
    fwd+bwd in one call; for ours and Flex, whose preparation a user pays every frame).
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
        return 12 * _qkv_bytes(inp)

    def cost(self, inp: BenchInputs) -> float:
        return inp.stats.pairs + inp.n_tokens


def _qkv_bytes(inp: BenchInputs) -> int:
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
            reason = "SPEC.md: float16/bfloat16 attention only on CUDA"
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
        return 10 * _qkv_bytes(inp) + 64 * inp.n_tokens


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
    CUDA is pinned to flash (the baseline the issue names); the masked variant to the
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
    as ``sdpa_dense``). On an H100 with torch 2.11 this is faster than the flash kernel
    ``sdpa_dense`` is pinned to, so the report's "x dense" ratios take the faster of the two."""

    name = "sdpa_dense_auto"
    pin_flash = False

    def unavailable_reason(self, device: torch.device, dtype: torch.dtype) -> str | None:
        if device.type != "cuda":
            return "the same call as sdpa_dense off CUDA"
        return None


class MaskedSDPA(Method):
    """SDPA with the exact (F, 1, T/F, T/F) boolean window mask: the same outputs as ours.
    Queries without candidates get their own key unmasked (so no row is fully masked, which
    would give NaN) and their output zeroed afterwards, as SPEC.md defines."""

    name = "sdpa_masked"

    def prepare(self, inp: BenchInputs) -> tuple[torch.Tensor, torch.Tensor]:
        grid = inp.grid
        nb = frame_blocks(inp)
        tf = inp.n_tokens // nb
        tab = window_tables(grid)
        r = _radius(grid)
        mask = torch.empty(nb, 1, tf, tf, dtype=torch.bool, device=inp.device)
        keys = torch.arange(tf, device=inp.device)
        rows = max(1, (1 << 24) // tf)  # bound the (rows, tf) temporaries to ~16M entries
        for b in range(nb):
            for i0 in range(0, tf, rows):
                qi = keys[i0:i0 + rows, None] + b * tf
                mask[b, 0, i0:i0 + rows] = window_rule(tab, qi, keys[None, :] + b * tf, r,
                                                       grid.n_theta, grid.exclude_same_image)
        has = inp.counts > 0
        diag = torch.arange(tf, device=inp.device)
        mask[:, 0, diag, diag] |= ~has.view(nb, tf)
        return mask, has

    def forward(self, inp: BenchInputs, state: Any, q: torch.Tensor, k: torch.Tensor,
                v: torch.Tensor) -> torch.Tensor:
        mask, has = state
        nb = mask.shape[0]
        backends = _sdpa_backends(inp.device, q.dtype, masked=True)
        out = _sdpa(_frames_view(q, nb), _frames_view(k, nb), _frames_view(v, nb), backends,
                    attn_mask=mask)
        return torch.where(has[:, None, None], _from_frames(out), 0)

    def estimate_bytes(self, inp: BenchInputs, pass_: str) -> int:
        nb = frame_blocks(inp)
        n_mask = nb * (inp.n_tokens // nb) ** 2
        # the bool mask, plus the additive float mask SDPA converts it to, plus slack
        need = n_mask * (1 + inp.q.element_size()) + 12 * _qkv_bytes(inp)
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
        r = _radius(grid)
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
            r, nt, excl = _radius(grid), grid.n_theta, grid.exclude_same_image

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
        return block_mask + 16 * _qkv_bytes(inp) + 16 * inp.n_tokens * inp.q.shape[1]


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
    n_theta (KERNELS.md, "Sorted space"). Each range marks the kv blocks it intersects in its
    query's block row; a difference array and a cumulative sum give the union per row.

    Returns kv_num_blocks (n_blocks,) int32 and kv_indices (n_blocks, n_blocks) int32 (the
    used blocks first, ascending), n_blocks = t_pad / block.
    """
    r, nt, nh = _radius(grid), grid.n_theta, grid.n_h
    device = grid.cell.device
    t = grid.cell.numel()
    n_blocks = t_pad // block
    cs = grid.cell[grid.order]  # sorted cells; invalid tokens (-1) sit at the end
    ok = cs >= 0
    f, v, u = _cell_coords(cs.clamp_min(0), nt, nh)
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


def methods_for(device: torch.device) -> list[Method]:
    """Every method of the report, ours first (one per registered backend)."""
    from crossdepth_ops.ops import registry

    ours: list[Method] = [Ours(name) for name in registry.BACKENDS]
    return [*ours, DenseSDPA(), DenseSDPAAuto(), MaskedSDPA(), FlexExact(), FlexKVBlocks(),
            PaddedGather()]
