"""Measuring: timing with an injectable clock, peak memory, the device's copy bandwidth and
matmul rate, and the machine description that goes into every results file."""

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
from dataclasses import dataclass
from typing import Any

import torch

import crossdepth_ops as cdo

Clock = Callable[[], float]


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (no-op off CUDA)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --------------------------------------------------------------------------- timing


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


def timed_once(fn: Callable[[], Any], device: torch.device,
               clock: Clock = time.perf_counter) -> float:
    """Seconds of one call of ``fn`` from an idle device to its completion (synchronised
    before and after, read from ``clock``)."""
    synchronize(device)
    start = clock()
    fn()
    synchronize(device)
    return clock() - start


def repeat_count(per_call: float, repeats: int, *, min_total_s: float, max_total_s: float | None,
                 max_repeats: int) -> int:
    """Timed calls for a call of ``per_call`` seconds: ``repeats``, more (up to
    ``max_repeats``) where they would take less than ``min_total_s`` in all (like
    ``timeit``'s autorange: a fast call gets enough samples for a stable median), fewer where
    they would exceed ``max_total_s`` (at least one)."""
    per_call = max(per_call, 1e-9)
    if min_total_s > 0:
        repeats = max(repeats, min(max_repeats, math.ceil(min_total_s / per_call)))
    if max_total_s is not None:
        repeats = max(1, min(repeats, int(max_total_s / per_call)))
    return repeats


def time_callable(
    fn: Callable[[], Any], device: torch.device, *, repeats: int, warmup: int,
    max_total_s: float | None = None, first_call: float | None = None,
    min_total_s: float = 0.0, max_repeats: int = 200, clock: Clock = time.perf_counter,
) -> Timing:
    """Median-able timings of ``fn``: ``warmup`` untimed calls (after the second, the rest are
    dropped once a call takes over a second: by then compilation and caches are settled),
    then ``repeat_count`` timed ones. ``first_call``: the time of a call the caller already
    made (then ``warmup`` may be 0). CUDA: CUDA events around each timed call, read after one
    final synchronisation; CPU: ``clock`` (``time.perf_counter``; tests pass a fake one)."""
    per_call = first_call
    for i in range(warmup):
        if i >= 2 and per_call is not None and per_call > 1.0:
            break
        per_call = timed_once(fn, device, clock)
        first_call = per_call if first_call is None else first_call
    if first_call is None or per_call is None:
        raise ValueError("time_callable: warmup must be >= 1 when first_call is not given")
    repeats = repeat_count(per_call, repeats, min_total_s=min_total_s, max_total_s=max_total_s,
                           max_repeats=max_repeats)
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
        times = [timed_once(fn, device, clock) for _ in range(repeats)]
    return Timing(times=times, first_call=first_call)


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


# --------------------------------------------------------------------------- memory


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


def fmt_bytes(n: float | None) -> str:
    """1536 -> "1.5 KiB"; None -> ""."""
    if n is None:
        return ""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def rel_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """Relative Frobenius difference ||a - b|| / ||b|| in float64 (0 when both are 0, inf
    when a is not finite or b is 0 and a is not)."""
    a64, b64 = a.double(), b.double()
    den = float(torch.linalg.vector_norm(b64))
    num = float(torch.linalg.vector_norm(a64 - b64))
    if not math.isfinite(num):
        return math.inf
    return num / den if den > 0 else (0.0 if num == 0 else math.inf)


# --------------------------------------------------------------------------- machine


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
