"""Backend registry: which backends exist, which can run on a device, and "auto".

Every backend is a module with ``availability(device) -> str | None`` (None when it can run
there, else the reason) and the five kernel functions of docs/backends.md.

Selection: ``backend="auto"`` takes the first available backend of ``AUTO_ORDER`` for the
tensors' device type; the environment variable ``CROSSDEPTH_OPS_BACKEND`` replaces "auto"
with a fixed name (an explicit ``backend=`` argument always wins). Asking for a backend that
cannot run raises ``RuntimeError`` with the reason.
"""

from __future__ import annotations

import functools
import importlib
import os
from types import ModuleType

import torch

BACKENDS: dict[str, str] = {
    "torch": "crossdepth_ops.backends.torch_ref",
    "cuda": "crossdepth_ops.backends.cuda",
    "warp": "crossdepth_ops.backends.warp",
}
BACKEND_NAMES = ("auto", *BACKENDS)

# Fastest first, as measured (benchmarks/results, docs/benchmarks.md).
AUTO_ORDER: dict[str, tuple[str, ...]] = {
    "cuda": ("cuda", "warp", "torch"),
    "cpu": ("warp", "torch"),
}

ENV_VAR = "CROSSDEPTH_OPS_BACKEND"


@functools.cache
def _import(name: str) -> ModuleType | str:
    try:
        return importlib.import_module(BACKENDS[name])
    except ImportError as exc:  # a backend whose module cannot import is unavailable
        return f"the {name!r} backend cannot be imported: {exc}"


@functools.cache
def _reason(name: str, device_type: str, index: int | None) -> str | None:
    module = _import(name)
    if isinstance(module, str):
        return module
    availability = getattr(module, "availability", None)
    if availability is None:
        return f"the {name!r} backend module {module.__name__} defines no availability()"
    return availability(torch.device(device_type, index))


def backend_unavailable_reason(name: str, device: torch.device) -> str | None:
    """None when backend ``name`` can run on ``device``, else why it cannot."""
    if name not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKEND_NAMES}, got {name!r}")
    return _reason(name, device.type, device.index)


def available_backends(device: torch.device) -> list[str]:
    """Names of the backends that can run on ``device``, fastest first."""
    preferred = AUTO_ORDER.get(device.type, ("torch",))
    names = [*preferred, *(n for n in BACKENDS if n not in preferred)]
    return [n for n in names if backend_unavailable_reason(n, device) is None]


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend name for a request ("auto" or a name) on ``device``.

    Under torch.compile the answer is taken once, at trace time, as a constant.
    """
    if not isinstance(backend, str) or backend not in BACKEND_NAMES:
        raise ValueError(f"backend: expected one of {BACKEND_NAMES}, got {backend!r}")
    return _resolve(backend, device.type, device.index)


@torch.compiler.assume_constant_result
def _resolve(backend: str, device_type: str, index: int | None) -> str:
    device = torch.device(device_type, index)
    if backend not in BACKEND_NAMES:
        raise ValueError(f"backend: expected one of {BACKEND_NAMES}, got {backend!r}")
    if backend == "auto":
        backend = os.environ.get(ENV_VAR, "auto") or "auto"
        if backend not in BACKEND_NAMES:
            raise ValueError(
                f"{ENV_VAR}: expected one of {BACKEND_NAMES}, got {backend!r}"
            )
    if backend == "auto":
        for name in AUTO_ORDER.get(device.type, ("torch",)):
            if backend_unavailable_reason(name, device) is None:
                return name
        return "torch"
    reason = backend_unavailable_reason(backend, device)
    if reason is not None:
        raise RuntimeError(f"backend {backend!r} is not available on {device}: {reason}")
    return backend


def kernels(name: str) -> ModuleType:
    """The module of a resolved backend name."""
    module = _import(name)
    if isinstance(module, str):
        raise RuntimeError(module)
    return module
