"""Warp runtime plumbing shared by the Warp kernels: lazy import, kernel cache, devices, launches.

Nothing here imports Warp at module import time. ``warp()`` imports and initialises it on the
first kernel call, so importing ``crossdepth_ops`` never pays Warp's start-up cost and never
compiles a kernel. A process that had not imported Warp before gets it quiet: no start-up
banner and no line per module load (see ``warp()``).

Every array a kernel touches is a torch tensor wrapped zero-copy (``wp.from_torch``), so torch's
allocator owns all memory (peak-memory numbers and CUDA graphs see it), and every launch goes to
torch's current CUDA stream, so Warp work is ordered with the surrounding torch work without any
synchronisation.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import functools
import importlib.util
import itertools
import os
import sys
from collections.abc import Iterator, Sequence
from types import ModuleType
from typing import Any

import torch

CACHE_ENV = "CROSSDEPTH_OPS_WARP_CACHE"
"""Environment variable naming Warp's kernel cache directory (Warp appends its version)."""

INSTALL_HINT = (
    "warp-lang is not installed: pip install 'warp-lang>=1.19' (the extra crossdepth_ops[warp])"
)


def installed() -> bool:
    """Whether warp-lang can be imported, found without importing it."""
    try:
        return importlib.util.find_spec("warp") is not None
    except (ImportError, ValueError):  # e.g. a warp entry in sys.modules without a spec
        return False


def unavailable_reason(device: torch.device) -> str | None:
    """Why the Warp backend cannot run on ``device``, or None when it can.

    warp-lang is importable (the package's import checked it). The CPU needs nothing more; CUDA
    devices also need Warp to see the device, which initialises Warp once.
    """
    if device.type == "cpu":
        return None
    if device.type != "cuda":
        return f"the warp backend runs on CPU and CUDA devices, got device type {device.type!r}"
    if not torch.cuda.is_available():
        return "torch sees no CUDA device"
    wp = warp()
    index = torch.cuda.current_device() if device.index is None else device.index
    count = wp.get_cuda_device_count()
    if index >= count:
        return (
            f"Warp sees {count} CUDA device(s), so it cannot run on {device} "
            "(no CUDA driver that Warp can use?)"
        )
    return None


@functools.cache
def warp() -> ModuleType:
    """Import and initialise Warp once, quiet, applying ``CROSSDEPTH_OPS_WARP_CACHE``.

    Quiet: when this is the process's first import of Warp, Warp's log level is raised to
    ``warp.LOG_WARNING``, which drops its start-up banner and its line per module load (both
    info messages) and keeps its warnings and errors. A program that wants them sets Warp's own
    setting, ``warp.config.log_level = warp.LOG_INFO``, either after the first crossdepth_ops
    call (module loads print again) or before it, having imported Warp itself (then this
    function changes no Warp setting of the program's but the cache directory, below).

    The cache variable is applied only while Warp has no cache directory yet, i.e. when
    crossdepth_ops is the first to initialise Warp and the program did not set
    ``warp.config.kernel_cache_dir`` itself; otherwise Warp's own setting stays in effect.
    """
    first_import = "warp" not in sys.modules
    import warp as wp  # noqa: PLC0415  (lazy on purpose: see the module docstring)

    if first_import:
        wp.config.log_level = wp.LOG_WARNING
    cache_dir = os.environ.get(CACHE_ENV)
    if cache_dir and wp.config.kernel_cache_dir is None:
        wp.config.kernel_cache_dir = cache_dir
    wp.init()
    return wp


def float_types(wp: ModuleType) -> dict[torch.dtype, Any]:
    """The Warp scalar type of each torch floating dtype the Warp kernels are compiled for."""
    return {torch.float32: wp.float32, torch.float64: wp.float64}


def wrap(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """Zero-copy Warp view of a torch tensor, without a gradient (autograd is torch's business).

    ``dtype`` (a Warp vector or matrix type) turns the tensor's trailing dims into elements of
    that type; None keeps the tensor's scalar type. Returns the light-weight array descriptor
    rather than a ``wp.array``: it is what a launch needs, and building it costs a fraction of
    a ``wp.array``.
    """
    return warp().from_torch(tensor, dtype=dtype, requires_grad=False, return_ctype=True)


@functools.cache
def _warp_device(device: torch.device) -> Any:
    return warp().device_from_torch(device)


def launch(
    kernel: Any, dim: int | tuple[int, ...], args: Sequence[Any], device: torch.device
) -> None:
    """Launch ``kernel`` over ``dim`` threads on torch's current stream of ``device``.

    Tensors in ``args`` are wrapped zero-copy; other arguments (Python scalars) pass through.
    The launch is asynchronous on CUDA; nothing here waits for the device.
    """
    wp = warp()
    inputs = [wrap(a) if isinstance(a, torch.Tensor) else a for a in args]
    if device.type == "cuda":
        wp.launch(kernel, dim=dim, inputs=inputs, stream=_current_stream(device))
    else:
        wp.launch(kernel, dim=dim, inputs=inputs, device=_warp_device(device))


MIN_TOKENS_PER_PART = 2048
"""Smallest range of tokens that ``launch_parallel`` gives a thread of its own."""

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_size = 0
_launched: set[int] = set()  # ids of the kernels that launch_parallel has launched before


def launch_parallel(
    kernel: Any, n: int, args: Sequence[Any], device: torch.device, chunk: int
) -> None:
    """Launch a token kernel over tokens [0, n), split over torch's CPU threads.

    Warp runs a CPU launch on the calling thread alone, so on the CPU this splits the tokens
    into up to ``torch.get_num_threads()`` parts (at least MIN_TOKENS_PER_PART tokens each) and
    launches them concurrently: on torch's own OpenMP threads where torch runs on OpenMP (see
    ``_OpenMP``), else from a thread pool. Warp's launch releases the GIL while the kernel
    runs. The parts take turns over chunks of ``chunk`` tokens (chunk c goes to part
    c mod n_parts), so that work concentrated in some stretch of the tokens is still shared
    evenly. ``kernel`` takes ``part: int, n_parts: int`` as its first parameters; its task i
    handles token ((i // chunk) * n_parts + part) * chunk + i % chunk and returns at once for
    a token >= n. Each token must be written by its own task only, so the split changes no
    result bit. The first launch of a kernel runs its parts one after the other, so that Warp
    loads the kernel's module once, on this thread. On CUDA: one launch, one part.
    """
    launch_parallel_steps([(kernel, args)], n, device, chunk)


def launch_parallel_steps(
    steps: Sequence[tuple[Any, Sequence[Any]]], n: int, device: torch.device, chunk: int
) -> None:
    """``launch_parallel(kernel, n, args, device, chunk)`` for each (kernel, args) of ``steps``,
    in order: a step starts once every part of the step before has finished. On torch's OpenMP
    team all steps run in one parallel region, with a team barrier between them (one fork and
    join for all, instead of one per step)."""
    n_parts = max(1, min(torch.get_num_threads(), n // MIN_TOKENS_PER_PART))
    wrapped = [
        (kernel, [wrap(a) if isinstance(a, torch.Tensor) else a for a in args])
        for kernel, args in steps
    ]
    if device.type == "cuda" or n_parts == 1:
        for kernel, inputs in wrapped:
            launch(kernel, n, [0, 1, *inputs], device)
        return
    n_chunks = -(-n // chunk)
    dims = [(n_chunks - part + n_parts - 1) // n_parts * chunk for part in range(n_parts)]
    phases = [
        [(kernel, dims[part], [part, n_parts, *inputs], device) for part in range(n_parts)]
        for kernel, inputs in wrapped
    ]
    if any(id(kernel) not in _launched for kernel, _ in wrapped):
        for phase in phases:
            for part in phase:
                launch(*part)
        _launched.update(id(kernel) for kernel, _ in wrapped)
        return
    openmp = _openmp()
    if openmp is not None:
        openmp.run(*phases)
        return
    global _pool, _pool_size
    if _pool_size < n_parts - 1:
        _pool = concurrent.futures.ThreadPoolExecutor(n_parts - 1, "crossdepth_ops_warp")
        _pool_size = n_parts - 1
    for phase in phases:
        futures = [_pool.submit(launch, *part) for part in phase[1:]]
        launch(*phase[0])
        for future in futures:
            future.result()


class _OpenMP:
    """Runs launches on torch's OpenMP thread team (one ``GOMP_parallel`` region).

    Why not a thread pool of our own: after every parallel torch op, libgomp's workers spin for
    milliseconds waiting for the next region (its default wait policy). Launch threads of our
    own then share the cores with those spinning workers; on the 2-core development CPU that
    made the paper pipeline about 1.5x slower (docs/warp.md, "CPU performance"). Inside an OpenMP
    region the spinning workers are the ones that run the launches.
    """

    def __init__(self, library: ctypes.CDLL) -> None:
        self._callback_type = ctypes.CFUNCTYPE(None, ctypes.c_void_p)
        self._parallel = library.GOMP_parallel
        # GOMP_parallel(fn, data, num_threads, flags): what ``#pragma omp parallel`` compiles to
        uint = ctypes.c_uint
        self._parallel.argtypes = [self._callback_type, ctypes.c_void_p, uint, uint]
        self._parallel.restype = None
        self._thread_num = library.omp_get_thread_num
        self._num_threads = library.omp_get_num_threads
        self._thread_num.restype = self._num_threads.restype = ctypes.c_int
        self._barrier = library.GOMP_barrier
        self._barrier.argtypes = []
        self._barrier.restype = None
        self._body = self._callback_type(self._run_share)
        # region data, keyed by the integer passed through GOMP_parallel's data pointer, so
        # that regions started by several Python threads at once never mix
        self._jobs: dict[int, tuple[tuple[list[tuple[Any, ...]], ...], list[BaseException]]] = {}
        self._next_key = itertools.count(1)

    def run(self, *phases: list[tuple[Any, ...]]) -> None:
        """Run ``launch(*arguments)`` for each entry of each phase, spread over the team, the
        phases one after the other (a team barrier between them)."""
        key = next(self._next_key)
        errors: list[BaseException] = []
        self._jobs[key] = (phases, errors)
        try:
            self._parallel(self._body, key, max(len(phase) for phase in phases), 0)
        finally:
            del self._jobs[key]
        if errors:
            raise errors[0]

    def _run_share(self, key: int) -> None:
        """One team thread's share of each phase: launches thread, thread + team size, ... (the
        team may be smaller than asked for, e.g. under OMP_THREAD_LIMIT). Every thread reaches
        every barrier, also after a failed launch, so an error never deadlocks the team."""
        phases, errors = self._jobs[key]
        for index, launches in enumerate(phases):
            if index > 0:
                self._barrier()  # a ctypes call: releases the GIL while it waits
            if errors:
                continue
            for i in range(self._thread_num(), len(launches), self._num_threads()):
                try:
                    launch(*launches[i])
                except BaseException as error:  # noqa: BLE001  (re-raised by run on the caller)
                    errors.append(error)


@functools.cache
def _openmp() -> _OpenMP | None:
    """torch's OpenMP runtime, when torch runs its CPU ops on GNU OpenMP (libgomp) on Linux
    (found among the process's loaded libraries, /proc/self/maps); None otherwise, or when
    CROSSDEPTH_OPS_WARP_OPENMP=0 (launch_parallel then falls back to a thread pool)."""
    if os.environ.get("CROSSDEPTH_OPS_WARP_OPENMP", "1") == "0":
        return None
    if "parallel backend: OpenMP" not in torch.__config__.parallel_info():
        return None
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "libgomp" in line}
    except OSError:
        return None
    torch_dir = os.path.dirname(torch.__file__)
    # torch's own copy first, should another library have brought a libgomp of its own
    for path in sorted(paths, key=lambda path: (not path.startswith(torch_dir), path)):
        try:
            return _OpenMP(ctypes.CDLL(path))
        except (OSError, AttributeError):
            continue
    return None


_streams: dict[torch.device, Any] = {}


def _current_stream(device: torch.device) -> Any:
    """Warp's handle of torch's current stream on ``device``.

    The handle of the last stream seen per device is kept: each new handle registers the stream
    with Warp, and Warp keys the scratch buffers of its sorts by that registration, so a fresh
    handle per call would re-allocate them on every sort.
    """
    torch_stream = torch.cuda.current_stream(device)
    handle = _streams.get(device)
    if handle is None or handle.cuda_stream != torch_stream.cuda_stream:
        handle = warp().stream_from_torch(torch_stream)
        _streams[device] = handle
    return handle


@contextlib.contextmanager
def torch_stream(device: torch.device) -> Iterator[None]:
    """Make torch's current stream Warp's current stream, for Warp library calls (e.g. sorts).

    ``sync_enter=False``: the work is already ordered on that one stream, no event is needed.
    """
    if device.type != "cuda":
        yield
        return
    with warp().ScopedStream(_current_stream(device), sync_enter=False):
        yield
