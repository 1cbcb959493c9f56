"""The ``crossdepth_ops::`` custom ops: one per kernel, a ``backend`` argument picks the code.

Each op has a fake (meta) implementation, so ``torch.compile`` traces it and
``torch.library.opcheck`` passes; ``windowed_attention`` has its backward registered with
``register_autograd``. The backend name reaching these ops is already resolved ("torch",
"cuda" or "warp"); inputs are already validated by ``crossdepth_ops.checks``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .registry import kernels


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
    cell, h_out = kernels(backend).cylinder_bin(
        points, frame_id, valid, h_range, n_frames, n_theta, n_h
    )
    # A custom op may not return one of its inputs.
    return cell, (h_out.clone() if h_out is h_range else h_out)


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
    if grad_out is None:
        return (None,) * 13
    q, k, v, out, lse, cell, image_id, order, offsets = ctx.saved_tensors
    n_theta, n_h, window, exclude, scale, backend = ctx.params
    dq, dk, dv = windowed_attention_backward_op(
        grad_out.contiguous(), q, k, v, out, lse, cell, image_id, order, offsets,
        n_theta, n_h, window, exclude, scale, backend,
    )
    return dq, dk, dv, None, None, None, None, None, None, None, None, None, None


windowed_attention_op.register_autograd(_backward, setup_context=_setup_context)
