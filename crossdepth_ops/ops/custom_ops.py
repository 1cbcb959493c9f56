"""The ``crossdepth_ops::`` custom ops: one per kernel, a ``backend`` argument picks the code.

Each op has a fake (meta) implementation, so ``torch.compile`` traces it and
``torch.library.opcheck`` passes; ``windowed_attention`` has its backward registered with
``register_autograd``. The backend name reaching these ops is already resolved ("torch",
"cuda" or "warp"); inputs are already validated by ``crossdepth_ops.checks``.

The public functions call the ops through :func:`cylinder_bin`, :func:`bucket_sort` and
:func:`windowed_attention` below. In plain eager mode (:func:`plain_eager`) these skip the
custom-op layer and call the same backend code directly (with an autograd.Function holding
the same backward), because a custom op costs about 60 us of host time per call in eager
mode (schema handling in torch.library) against about 5 us for the direct call; everywhere
else (torch.compile, export, fake or meta tensors, tensor subclasses, torch function and
dispatch modes) they go through the ops. Both paths run the same kernels on the same
arguments, so the results are bit-identical.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .registry import kernels

_PLAIN_TENSOR_TYPES = (Tensor, torch.nn.Parameter)


def plain_eager(*tensors: Tensor | None) -> bool:
    """True when a call may bypass the custom-op layer: not being traced (torch.compile,
    export), no torch.func transform (grad, vmap, ...), no torch function or dispatch mode
    active (a ``with torch.device(...)`` block counts as one), and every tensor a plain (or
    Parameter) tensor that is not on the meta device."""
    if torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active():
        return False
    if torch._C._len_torch_function_stack() or torch._C._len_torch_dispatch_stack():
        return False
    return all(
        t is None or (type(t) in _PLAIN_TENSOR_TYPES and not t.is_meta) for t in tensors
    )


def _lse_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


@torch.library.custom_op("crossdepth_ops::cylinder_bin", mutates_args=())
def cylinder_bin_op(
    points: Tensor,
    frame_id: Tensor,
    valid: Tensor,
    h_range: Tensor | None,
    n_frames: int,
    n_theta: int,
    n_h: int,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """(T, 3) points -> cell (T,) int64, h_range (n_frames, 2)."""
    return _cylinder_bin(points, frame_id, valid, h_range, n_frames, n_theta, n_h, backend)


def _cylinder_bin(points, frame_id, valid, h_range, n_frames, n_theta, n_h, backend):
    cell, h_out = kernels(backend).cylinder_bin(
        points, frame_id, valid, h_range, n_frames, n_theta, n_h
    )
    # A custom op may not return one of its inputs.
    return cell, (h_out.clone() if h_out is h_range else h_out)


def cylinder_bin(
    points: Tensor,
    frame_id: Tensor,
    valid: Tensor,
    h_range: Tensor | None,
    n_frames: int,
    n_theta: int,
    n_h: int,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """The ``cylinder_bin`` op, or its body directly in plain eager mode."""
    if plain_eager(points, frame_id, valid, h_range):
        return _cylinder_bin(points, frame_id, valid, h_range, n_frames, n_theta, n_h, backend)
    return cylinder_bin_op(points, frame_id, valid, h_range, n_frames, n_theta, n_h, backend)


@cylinder_bin_op.register_fake
def _(points, frame_id, valid, h_range, n_frames, n_theta, n_h, backend):
    cell = points.new_empty((points.shape[0],), dtype=torch.int64)
    return cell, points.new_empty((n_frames, 2))


@torch.library.custom_op("crossdepth_ops::bucket_sort", mutates_args=())
def bucket_sort_op(cell: Tensor, n_cells: int, backend: str) -> tuple[Tensor, Tensor, Tensor]:
    """cell (T,) -> order (T,), offsets (n_cells + 1,), max_occupancy () int64."""
    return kernels(backend).bucket_sort(cell, n_cells)


@bucket_sort_op.register_fake
def _(cell, n_cells, backend):
    return (
        torch.empty_like(cell),
        cell.new_empty((n_cells + 1,)),
        cell.new_empty(()),
    )


def bucket_sort(cell: Tensor, n_cells: int, backend: str) -> tuple[Tensor, Tensor, Tensor]:
    """The ``bucket_sort`` op, or its body directly in plain eager mode."""
    if plain_eager(cell):
        return kernels(backend).bucket_sort(cell, n_cells)
    return bucket_sort_op(cell, n_cells, backend)


@torch.library.custom_op("crossdepth_ops::window_neighbors", mutates_args=())
def window_neighbors_op(
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """-> nbr_offsets (T + 1,), nbr_index (nnz,) int64."""
    return kernels(backend).window_neighbors(
        cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
    )


@window_neighbors_op.register_fake
def _(cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image, backend):
    nnz = torch.library.get_ctx().new_dynamic_size()
    return cell.new_empty((cell.shape[0] + 1,)), cell.new_empty((nnz,))


@torch.library.custom_op("crossdepth_ops::windowed_attention", mutates_args=())
def windowed_attention_op(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """q, k, v (T, H, C) -> out (T, H, C), lse (T, H)."""
    return kernels(backend).windowed_attention_fwd(
        q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image, scale
    )


@windowed_attention_op.register_fake
def _(q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude, scale, backend):
    return torch.empty_like(q), q.new_empty(q.shape[:2], dtype=_lse_dtype(q.dtype))


@torch.library.custom_op("crossdepth_ops::windowed_attention_backward", mutates_args=())
def windowed_attention_backward_op(
    grad_out: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    out: Tensor,
    lse: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
    backend: str,
) -> tuple[Tensor, Tensor, Tensor]:
    """-> dq, dk, dv (T, H, C)."""
    return kernels(backend).windowed_attention_bwd(
        grad_out, q, k, v, out, lse, cell, image_id, order, offsets,
        n_theta, n_h, window, exclude_same_image, scale,
    )


@windowed_attention_backward_op.register_fake
def _(grad_out, q, k, v, out, lse, cell, image_id, order, offsets, *args):
    return torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)


def _setup_context(ctx, inputs, output) -> None:
    q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude, scale, backend = inputs
    out, lse = output
    ctx.save_for_backward(q, k, v, out, lse, cell, image_id, order, offsets)
    ctx.params = (n_theta, n_h, window, exclude, scale, backend)
    ctx.mark_non_differentiable(lse)
    # lse has no gradient: skip autograd's zero fill of grad_lse before every backward.
    ctx.set_materialize_grads(False)


def _backward(ctx, grad_out, grad_lse):
    """The backward of windowed_attention_op and of _EagerWindowedAttention: the backward op,
    or its backend call directly in plain eager mode."""
    if grad_out is None:
        return (None,) * 13
    q, k, v, out, lse, cell, image_id, order, offsets = ctx.saved_tensors
    n_theta, n_h, window, exclude, scale, backend = ctx.params
    args = (grad_out.contiguous(), q, k, v, out, lse, cell, image_id, order, offsets,
            n_theta, n_h, window, exclude, scale, backend)
    if plain_eager(*args[:10]):
        dq, dk, dv = kernels(backend).windowed_attention_bwd(*args[:-1])
    else:
        dq, dk, dv = windowed_attention_backward_op(*args)
    return dq, dk, dv, None, None, None, None, None, None, None, None, None, None


windowed_attention_op.register_autograd(_backward, setup_context=_setup_context)


class _EagerWindowedAttention(torch.autograd.Function):
    """windowed_attention_op's forward and backward without the custom-op layer (plain eager
    mode only): the same backend calls, the same saved tensors and the same gradients.
    (forward takes ctx itself: a separate setup_context makes every apply bind its arguments
    through inspect.signature, about 50 us.)"""

    @staticmethod
    def forward(ctx, *inputs):
        output = kernels(inputs[-1]).windowed_attention_fwd(*inputs[:-1])
        _setup_context(ctx, inputs, output)
        return output

    @staticmethod
    def backward(ctx, grad_out, grad_lse):
        return _backward(ctx, grad_out, grad_lse)


def windowed_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
    scale: float,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """The ``windowed_attention`` op (with its autograd), or the same forward and backward
    through an autograd.Function in plain eager mode."""
    args = (q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image,
            scale, backend)
    if not plain_eager(q, k, v, cell, image_id, order, offsets):
        return windowed_attention_op(*args)
    if torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad):
        return _EagerWindowedAttention.apply(*args)
    return kernels(backend).windowed_attention_fwd(*args[:-1])
