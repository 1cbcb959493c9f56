"""The ``crossdepth_ops::`` operators: one per kernel, each defined once.

Every kernel of docs/backends.md is one operator, defined with the low-level torch.library
API (``Library.define``, one ``CompositeExplicitAutograd`` implementation for every device,
a fall-through at the Autograd key, ``register_fake``); its trailing ``str backend``
argument names the resolved backend module that runs it. The
public functions always call these operators, in eager mode, under torch.compile and
torch.export alike, so there is one path from a public call to its kernel. The attention's
gradient is :class:`WindowedAttention`, one autograd.Function around the forward and the
backward operators.

The implementations run the kernels without grad mode (an operator called directly on
tensors that require grad returns outputs without a graph; :class:`WindowedAttention` is the
differentiable form) and without autocast: each backend computes in the precision
docs/spec.md section 4 fixes for the inputs' dtype (the public function has cast the inputs
to the autocast dtype already).

The operators of the CUDA extension (``crossdepth_ops::cuda_*``, csrc/register.cpp) get
their fake implementations here as well, so they trace on their own (:func:`register_cuda_fakes`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .registry import kernels

LIB = torch.library.Library("crossdepth_ops", "FRAGMENT")

_GRID = "Tensor cell, Tensor image_id, Tensor order, Tensor offsets, int n_theta, int n_h, " \
        "int window, bool exclude_same_image"
SCHEMAS = {
    "cylinder_bin": "cylinder_bin(Tensor points, Tensor frame_id, Tensor valid, "
                    "Tensor? h_range, SymInt n_frames, int n_theta, int n_h, str backend) "
                    "-> (Tensor, Tensor)",
    "bucket_sort": "bucket_sort(Tensor cell, SymInt n_cells, str backend) "
                   "-> (Tensor, Tensor, Tensor)",
    "window_neighbors": f"window_neighbors({_GRID}, str backend) -> (Tensor, Tensor)",
    "windowed_attention_fwd": f"windowed_attention_fwd(Tensor q, Tensor k, Tensor v, {_GRID}, "
                              "float scale, str backend) -> (Tensor, Tensor)",
    "windowed_attention_bwd": "windowed_attention_bwd(Tensor grad_out, Tensor q, Tensor k, "
                              f"Tensor v, Tensor out, Tensor lse, {_GRID}, float scale, "
                              "str backend) -> (Tensor, Tensor, Tensor)",
}


_NO_CHANGE = contextlib.nullcontext()


def _kernel_mode(t: Tensor) -> contextlib.AbstractContextManager:
    """Grad mode and autocast off for ``t``'s device type while a kernel runs: the operators
    are not differentiable themselves (WindowedAttention is), and each backend computes in
    its own precision."""
    device_type = t.device.type
    if not torch.is_autocast_enabled(device_type):
        # Inside WindowedAttention grad mode is off already.
        return torch.no_grad() if torch.is_grad_enabled() else _NO_CHANGE
    stack = contextlib.ExitStack()
    stack.enter_context(torch.no_grad())
    stack.enter_context(torch.autocast(device_type, enabled=False))
    return stack


def lse_dtype(dtype: torch.dtype) -> torch.dtype:
    """The lse dtype of the attention for q's dtype (docs/spec.md section 4)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def _cylinder_bin(
    points: Tensor, frame_id: Tensor, valid: Tensor, h_range: Tensor | None, n_frames: int,
    n_theta: int, n_h: int, backend: str,
) -> tuple[Tensor, Tensor]:
    with _kernel_mode(points):
        cell, h_out = kernels(backend).cylinder_bin(
            points, frame_id, valid, h_range, n_frames, n_theta, n_h
        )
    # An operator's outputs may not alias its inputs; a given h_range comes back as is.
    return cell, (h_out.clone() if h_out is h_range else h_out)


def _bucket_sort(cell: Tensor, n_cells: int, backend: str) -> tuple[Tensor, Tensor, Tensor]:
    with _kernel_mode(cell):
        return kernels(backend).bucket_sort(cell, n_cells)


def _window_neighbors(
    cell: Tensor, image_id: Tensor, order: Tensor, offsets: Tensor, n_theta: int, n_h: int,
    window: int, exclude_same_image: bool, backend: str,
) -> tuple[Tensor, Tensor]:
    with _kernel_mode(cell):
        return kernels(backend).window_neighbors(
            cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
        )


def _windowed_attention_fwd(
    q: Tensor, k: Tensor, v: Tensor, cell: Tensor, image_id: Tensor, order: Tensor,
    offsets: Tensor, n_theta: int, n_h: int, window: int, exclude_same_image: bool,
    scale: float, backend: str,
) -> tuple[Tensor, Tensor]:
    with _kernel_mode(q):
        return kernels(backend).windowed_attention_fwd(
            q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image,
            scale,
        )


def _windowed_attention_bwd(
    grad_out: Tensor, q: Tensor, k: Tensor, v: Tensor, out: Tensor, lse: Tensor, cell: Tensor,
    image_id: Tensor, order: Tensor, offsets: Tensor, n_theta: int, n_h: int, window: int,
    exclude_same_image: bool, scale: float, backend: str,
) -> tuple[Tensor, Tensor, Tensor]:
    with _kernel_mode(q):
        return kernels(backend).windowed_attention_bwd(
            grad_out, q, k, v, out, lse, cell, image_id, order, offsets, n_theta, n_h, window,
            exclude_same_image, scale,
        )


# Fake (meta) kernels: output shapes and dtypes only. The CUDA extension's operators share
# them, so they take any trailing arguments.
def _fake_cylinder_bin(
    points: Tensor, frame_id: Tensor, valid: Tensor, h_range: Tensor | None, n_frames: int,
    *rest: object,
) -> tuple[Tensor, Tensor]:
    cell = points.new_empty((points.shape[0],), dtype=torch.int64)
    return cell, points.new_empty((n_frames, 2))


def _fake_bucket_sort(cell: Tensor, n_cells: int, *rest: object) -> tuple[Tensor, Tensor, Tensor]:
    return torch.empty_like(cell), cell.new_empty((n_cells + 1,)), cell.new_empty(())


def _fake_window_neighbors(cell: Tensor, *rest: object) -> tuple[Tensor, Tensor]:
    nnz = torch.library.get_ctx().new_dynamic_size()
    return cell.new_empty((cell.shape[0] + 1,)), cell.new_empty((nnz,))


def _fake_windowed_attention_fwd(
    q: Tensor, k: Tensor, v: Tensor, *rest: object
) -> tuple[Tensor, Tensor]:
    return torch.empty_like(q), q.new_empty(q.shape[:2], dtype=lse_dtype(q.dtype))


def _fake_windowed_attention_bwd(
    grad_out: Tensor, q: Tensor, k: Tensor, v: Tensor, *rest: object
) -> tuple[Tensor, Tensor, Tensor]:
    return torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)


IMPLS: dict[str, tuple[Callable[..., Any], Callable[..., Any]]] = {
    "cylinder_bin": (_cylinder_bin, _fake_cylinder_bin),
    "bucket_sort": (_bucket_sort, _fake_bucket_sort),
    "window_neighbors": (_window_neighbors, _fake_window_neighbors),
    "windowed_attention_fwd": (_windowed_attention_fwd, _fake_windowed_attention_fwd),
    "windowed_attention_bwd": (_windowed_attention_bwd, _fake_windowed_attention_bwd),
}

for _name, (_impl, _fake) in IMPLS.items():
    LIB.define(SCHEMAS[_name])
    # One implementation for every device: the backend argument picks the code.
    LIB.impl(_name, _impl, "CompositeExplicitAutograd")
    # Not differentiable as operators (WindowedAttention is the differentiable form): autograd
    # passes through without the not-implemented fallback's graph and warning.
    LIB.impl(_name, torch.library.fallthrough_kernel, "Autograd")
    torch.library.register_fake(f"crossdepth_ops::{_name}", _fake, lib=LIB)

cylinder_bin_op = torch.ops.crossdepth_ops.cylinder_bin.default
bucket_sort_op = torch.ops.crossdepth_ops.bucket_sort.default
window_neighbors_op = torch.ops.crossdepth_ops.window_neighbors.default
windowed_attention_fwd_op = torch.ops.crossdepth_ops.windowed_attention_fwd.default
windowed_attention_bwd_op = torch.ops.crossdepth_ops.windowed_attention_bwd.default


# The CUDA extension's operators take the kernel functions' arguments (no backend name).
CUDA_FAKES: dict[str, Callable[..., Any]] = {
    "cuda_cylinder_bin": _fake_cylinder_bin,
    "cuda_bucket_sort": _fake_bucket_sort,
    "cuda_window_neighbors": _fake_window_neighbors,
    "cuda_windowed_attention_fwd": _fake_windowed_attention_fwd,
    "cuda_windowed_attention_bwd": _fake_windowed_attention_bwd,
}


def register_cuda_fakes(lib: torch.library.Library) -> list[str]:
    """Register the fake implementations of the CUDA extension's operators that exist.

    Args:
        lib: the library holding the registrations (they last as long as it does).

    Returns:
        The names registered (none where the extension is not loaded).
    """
    done = []
    for name, fake in CUDA_FAKES.items():
        if hasattr(torch.ops.crossdepth_ops, name):
            torch.library.register_fake(f"crossdepth_ops::{name}", fake, lib=lib)
            done.append(name)
    return done


try:
    from crossdepth_ops import _C  # noqa: F401  (the import registers the cuda_* operators)
except ImportError:  # no extension: nothing to register
    pass
CUDA_LIB = torch.library.Library("crossdepth_ops", "FRAGMENT")
register_cuda_fakes(CUDA_LIB)


class _DoubleBackwardError(torch.autograd.Function):
    """Identity on the gradients whose own backward raises: a second derivative through the
    attention (``create_graph=True``, then a gradient of the gradients) fails clearly, on
    every backend, instead of giving zero or NaN."""

    @staticmethod
    def forward(ctx, anchor: Tensor, *grads: Tensor) -> tuple[Tensor, ...]:
        # anchor (an input that requires grad) makes every output require grad.
        return tuple(g.detach() for g in grads)

    @staticmethod
    def backward(ctx, *grad_grads: Tensor) -> None:
        raise RuntimeError(
            "crossdepth_ops.windowed_attention: double backward is not supported (its "
            "backward is not differentiable); use first-order gradients only"
        )


class WindowedAttention(torch.autograd.Function):
    """out, lse = windowed_attention_fwd(...), differentiable in q, k and v.

    Args of apply: q, k, v (T, H, C) contiguous, the :class:`~crossdepth_ops.grid.GridArgs`
    fields, scale, backend (resolved). lse is not differentiable.
    """

    @staticmethod
    def forward(ctx, q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude,
                scale, backend):
        out, lse = windowed_attention_fwd_op(
            q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude, scale,
            backend,
        )
        ctx.save_for_backward(q, k, v, out, lse, cell, image_id, order, offsets)
        ctx.params = (n_theta, n_h, window, exclude, scale, backend)
        ctx.mark_non_differentiable(lse)
        # lse has no gradient: skip autograd's zero fill of grad_lse before every backward.
        ctx.set_materialize_grads(False)
        return out, lse

    @staticmethod
    def backward(ctx, grad_out, grad_lse):
        if grad_out is None:
            return (None,) * 13
        q, k, v, out, lse, cell, image_id, order, offsets = ctx.saved_tensors
        with torch.no_grad():
            grads = windowed_attention_bwd_op(
                grad_out.contiguous(), q, k, v, out, lse, cell, image_id, order, offsets,
                *ctx.params,
            )
        if torch.is_grad_enabled():  # create_graph=True: make a second derivative fail
            anchor = next(t for t in (q, k, v) if t.requires_grad)
            grads = _DoubleBackwardError.apply(anchor, *grads)
        return (*grads, *(None,) * 10)
