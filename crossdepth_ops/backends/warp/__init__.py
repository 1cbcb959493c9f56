"""Warp backend: the four ops as NVIDIA Warp kernels, on the CPU and on CUDA devices.

Needs the optional warp-lang (the extra ``crossdepth_ops[warp]``): without it, importing
this package raises ModuleNotFoundError with that hint, which the backend registry reports as
the reason the backend is unavailable.

Importing this package neither imports nor initialises Warp and compiles nothing: Warp is
imported on the first kernel call (see ``_runtime``), and each op module's kernels are
compiled on their first launch, or ahead of time by :func:`warm_cache`. Compiled modules are
kept in Warp's kernel cache (``CROSSDEPTH_OPS_WARP_CACHE`` sets its directory), so later
processes only load them. docs/warp.md gives the cache location and the timings.

Inputs are validated and contiguous (crossdepth_ops.functional); outputs and temporaries are
torch tensors, launches go to torch's current CUDA stream, and nothing synchronises with the
host except window_neighbors' list size. float32 and float64; float16/bfloat16 raise TypeError.
"""

from __future__ import annotations

import torch

from . import _runtime

if not _runtime.installed():
    raise ModuleNotFoundError(_runtime.INSTALL_HINT, name="warp")

from . import bucket_sort as _bucket_sort_module
from . import cylinder_bin as _cylinder_bin_module
from . import window_neighbors as _window_neighbors_module
from . import windowed_attention as _windowed_attention_module
from .bucket_sort import bucket_sort
from .cylinder_bin import cylinder_bin
from .window_neighbors import window_neighbors
from .windowed_attention import windowed_attention_bwd, windowed_attention_fwd

__all__ = [
    "availability",
    "bucket_sort",
    "cylinder_bin",
    "warm_cache",
    "window_neighbors",
    "windowed_attention_bwd",
    "windowed_attention_fwd",
]

_OP_MODULES = (
    _cylinder_bin_module,
    _bucket_sort_module,
    _window_neighbors_module,
    _windowed_attention_module,
)


def availability(device: torch.device) -> str | None:
    """None when the Warp backend can run on ``device``, else the reason.

    Usable: the device is the CPU or a CUDA device that Warp sees (warp-lang is importable, or
    this package would not be). For the CPU this does not import Warp; for a CUDA device it
    initialises Warp once.
    """
    return _runtime.unavailable_reason(device)


def warm_cache(device: torch.device | str = "cpu") -> None:
    """Compile (or load from the kernel cache) every Warp kernel of this backend for ``device``.

    Run it once after installing, e.g. ``python -c "import crossdepth_ops.backends.warp as w;
    w.warm_cache()"``, so that no later first call pays the compile time (docs/warp.md).
    """
    device = torch.device(device)
    reason = availability(device)
    if reason is not None:
        raise RuntimeError(f"the warp backend is not available on {device}: {reason}")
    wp = _runtime.warp()
    for module in _OP_MODULES:
        module._kernels()  # defines the module's kernels and their float32/float64 overloads
        wp.load_module(module.__name__, device=wp.device_from_torch(device))
