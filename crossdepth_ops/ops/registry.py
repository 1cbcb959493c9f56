"""Backend registry: which backends exist, which can run a call, and what "auto" picks.

Every backend is a module with ``availability(device) -> str | None`` (None when it can run
on that device, else the reason) and the five kernel functions of docs/backends.md. A
backend whose module is absent or fails to import is unavailable, with the import error as
its reason.

What a backend's attention accepts beyond the device (dtypes, largest head dim C) is
``ATTENTION_SUPPORT``. ``backend="auto"`` takes, in the order of ``AUTO_ORDER`` for the
tensors' device type, the first backend that is available and supports the call (device,
dtype, head dim); :func:`backend_unavailable_reason` gives the reason each one was passed
over. The environment variable ``CROSSDEPTH_OPS_BACKEND`` (user configuration, docs/spec.md
section 6) replaces "auto" with a fixed name; an explicit ``backend=`` argument always wins.
Asking for a backend that cannot run raises ``RuntimeError`` with the reason.
"""

from __future__ import annotations

import functools
import importlib
import os
from types import ModuleType
from typing import NamedTuple

import torch

BACKENDS: dict[str, str] = {
    "torch": "crossdepth_ops.backends.torch_ref",
    "cuda": "crossdepth_ops.backends.cuda",
    "triton": "crossdepth_ops.backends.triton",
    "warp": "crossdepth_ops.backends.warp",
}
BACKEND_NAMES = ("auto", *BACKENDS)

# Fastest first (docs/benchmarks.md); device types not listed have the torch backend only.
AUTO_ORDER: dict[str, tuple[str, ...]] = {
    "cuda": ("cuda", "triton", "warp", "torch"),
    "cpu": ("warp", "torch"),
}

ENV_VAR = "CROSSDEPTH_OPS_BACKEND"

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


class AttentionSupport(NamedTuple):
    """What a backend's attention accepts besides the device."""

    dtypes: tuple[torch.dtype, ...]
    max_head_dim: int | None  # None: any C


ATTENTION_SUPPORT: dict[str, AttentionSupport] = {
    "torch": AttentionSupport(FLOAT_DTYPES, None),
    # The CUDA kernels hold at most 8 channels in each of a warp's 32 lanes
    # (csrc/cuda/attention.cuh kMaxHeadDim).
    "cuda": AttentionSupport(FLOAT_DTYPES, 256),
    "triton": AttentionSupport((torch.float16, torch.bfloat16, torch.float32), 256),
    "warp": AttentionSupport((torch.float32, torch.float64), None),
}


@functools.cache
def _import(name: str) -> ModuleType | str:
    try:
        return importlib.import_module(BACKENDS[name])
    except ImportError as exc:  # an absent or unbuildable backend is unavailable
        return f"the {name!r} backend cannot be imported: {exc}"


@functools.cache
def _device_reason(name: str, device_type: str, index: int | None) -> str | None:
    module = _import(name)
    if isinstance(module, str):
        return module
    availability = getattr(module, "availability", None)
    if availability is None:
        return f"the {name!r} backend module {module.__name__} defines no availability()"
    return availability(torch.device(device_type, index))


def _too_wide(head_dim: int | None) -> tuple[str, ...]:
    """The backends whose attention cannot take head dim ``head_dim`` (a Python answer even
    for a symbolic C under dynamic shapes: the comparison becomes a guard)."""
    if head_dim is None:
        return ()
    return tuple(
        name for name, support in ATTENTION_SUPPORT.items()
        if support.max_head_dim is not None and head_dim > support.max_head_dim
    )


def _support_reason(
    name: str, dtype: torch.dtype | None, too_wide: tuple[str, ...], head_dim: int | None = None
) -> str | None:
    support = ATTENTION_SUPPORT[name]
    if dtype is not None and dtype not in support.dtypes:
        return f"the {name!r} backend supports dtypes {support.dtypes}, got {dtype}"
    if name in too_wide:
        got = "" if head_dim is None else f", got C = {head_dim}"
        return f"the {name!r} backend supports head dims C <= {support.max_head_dim}{got}"
    return None


def _check_name(name: object, what: str = "backend") -> str:
    if not isinstance(name, str) or name not in BACKEND_NAMES:
        raise ValueError(f"{what}: expected one of {BACKEND_NAMES}, got {name!r}")
    return name


def backend_unavailable_reason(
    name: str,
    device: torch.device,
    *,
    dtype: torch.dtype | None = None,
    head_dim: int | None = None,
) -> str | None:
    """None when backend ``name`` can run on ``device``, else why it cannot.

    With ``dtype`` and ``head_dim`` (the attention's q dtype and C), also whether its
    attention supports them. ``name="auto"`` names the backend auto picks, and why each one
    before it was passed over (None when auto picks the first of its order).
    """
    _check_name(name)
    too_wide = _too_wide(head_dim)
    if name == "auto":
        picked, skipped = _auto(device.type, device.index, dtype, too_wide)
        if not skipped:
            return None
        reasons = "; ".join(f"{n}: {why}" for n, why in skipped)
        return f"auto picks {picked!r} on {device}; passed over {reasons}"
    return _device_reason(name, device.type, device.index) or _support_reason(
        name, dtype, too_wide, head_dim
    )


def available_backends(device: torch.device) -> list[str]:
    """Names of the backends that can run on ``device``, in auto's order."""
    preferred = AUTO_ORDER.get(device.type, ("torch",))
    names = [*preferred, *(n for n in BACKENDS if n not in preferred)]
    return [n for n in names if _device_reason(n, device.type, device.index) is None]


@functools.cache
def _auto(
    device_type: str, index: int | None, dtype: torch.dtype | None, too_wide: tuple[str, ...]
) -> tuple[str, tuple[tuple[str, str], ...]]:
    """(the backend auto picks, ((name, reason) of each backend passed over before it))."""
    skipped = []
    for name in AUTO_ORDER.get(device_type, ("torch",)):
        reason = _device_reason(name, device_type, index) or _support_reason(
            name, dtype, too_wide
        )
        if reason is None:
            return name, tuple(skipped)
        skipped.append((name, reason))
    # Nothing supports the call (e.g. an integer dtype): the torch backend's checks say why.
    return "torch", tuple(skipped)


@torch.compiler.assume_constant_result
def _resolve(
    backend: str, device_type: str, index: int | None, dtype: torch.dtype | None,
    too_wide: tuple[str, ...],
) -> str:
    """resolve_backend's answer; under torch.compile taken once, at trace time."""
    if backend == "auto":
        backend = os.environ.get(ENV_VAR) or "auto"
        if backend not in BACKEND_NAMES:
            raise ValueError(f"{ENV_VAR}: expected one of {BACKEND_NAMES}, got {backend!r}")
    if backend == "auto":
        return _auto(device_type, index, dtype, too_wide)[0]
    reason = _device_reason(backend, device_type, index)
    if reason is not None:
        device = torch.device(device_type, index)
        raise RuntimeError(f"backend {backend!r} is not available on {device}: {reason}")
    return backend


def resolve_backend(
    backend: str,
    device: torch.device,
    *,
    dtype: torch.dtype | None = None,
    head_dim: int | None = None,
) -> str:
    """The concrete backend name for a request ("auto" or a name) on ``device``.

    "auto" also takes ``dtype`` and ``head_dim`` (the attention's) into account; a named
    backend is checked for the device only (the public functions' argument checks report an
    unsupported dtype or head dim with the argument's name).

    Raises:
        ValueError: an unknown name (argument or environment variable).
        RuntimeError: a named backend that cannot run on ``device``, with the reason.
    """
    if backend not in BACKEND_NAMES or not isinstance(backend, str):
        _check_name(backend)
    return _resolve(backend, device.type, device.index, dtype, _too_wide(head_dim))


def kernels(name: str) -> ModuleType:
    """The module of a resolved backend name."""
    module = _import(name)
    if isinstance(module, str):
        raise RuntimeError(module)
    return module
