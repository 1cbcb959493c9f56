"""The C++/CUDA backend: the kernels of ``csrc/`` behind the docs/backends.md contract.

Importing ``crossdepth_ops._C`` registers ``torch.ops.crossdepth_ops.cuda_*`` (one operator
per kernel, ``csrc/register.cpp``); the functions below call them with the validated,
contiguous tensors the public layer hands over. Every kernel runs on the current CUDA stream;
``window_neighbors`` is the only one that reads a value (the list size) back to the host.
"""

from __future__ import annotations

import torch
from torch import Tensor

try:
    from crossdepth_ops import _C  # noqa: F401  (the import registers the operators)
except ImportError as exc:  # a CPU-only install, or a build against another torch
    _IMPORT_ERROR: str | None = f"{type(exc).__name__}: {exc}"
else:
    _IMPORT_ERROR = None

__all__ = [
    "availability",
    "bucket_sort",
    "cylinder_bin",
    "window_neighbors",
    "windowed_attention_bwd",
    "windowed_attention_fwd",
]


def availability(device: torch.device) -> str | None:
    """None when the extension is built and ``device`` is a usable CUDA device, else why not."""
    if _IMPORT_ERROR is not None:
        return f"the C++/CUDA extension crossdepth_ops._C is not built: {_IMPORT_ERROR}"
    if device.type != "cuda":
        return f"the cuda backend needs CUDA tensors, got device {device}"
    if not torch.cuda.is_available():
        return "the cuda backend needs a CUDA device, and torch.cuda.is_available() is False"
    return None


def cylinder_bin(
    points: Tensor,
    frame_id: Tensor,
    valid: Tensor,
    h_range: Tensor | None,
    n_frames: int,
    n_theta: int,
    n_h: int,
) -> tuple[Tensor, Tensor]:
    """Cells of the tokens (csrc/cuda/cylinder_bin.cu).

    Args:
        points: (T, 3) float32/float64; frame_id: (T,) int64; valid: (T,) bool.
        h_range: (n_frames, 2) points.dtype, or None to reduce it per frame on the device.
        n_frames, n_theta, n_h: grid size.

    Returns:
        cell (T,) int64 (-1 for invalid tokens), h_range (n_frames, 2) points.dtype.
    """
    return torch.ops.crossdepth_ops.cuda_cylinder_bin(
        points, frame_id, valid, h_range, n_frames, n_theta, n_h
    )


def bucket_sort(cell: Tensor, n_cells: int) -> tuple[Tensor, Tensor, Tensor]:
    """Stable CUB radix sort by cell (csrc/cuda/bucket_sort.cu).

    Args:
        cell: (T,) int64, -1 or in [0, n_cells).

    Returns:
        order (T,) int64, offsets (n_cells + 1,) int64, max_occupancy () int64.
    """
    return torch.ops.crossdepth_ops.cuda_bucket_sort(cell, n_cells)


def window_neighbors(
    cell: Tensor,
    image_id: Tensor,
    order: Tensor,
    offsets: Tensor,
    n_theta: int,
    n_h: int,
    window: int,
    exclude_same_image: bool,
) -> tuple[Tensor, Tensor]:
    """Explicit candidate lists, canonical order (csrc/cuda/window_neighbors.cu).

    Args:
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.

    Returns:
        nbr_offsets (T + 1,) int64 and nbr_index (nnz,) int64. Reads nnz on the host.
    """
    return torch.ops.crossdepth_ops.cuda_window_neighbors(
        cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image
    )


def windowed_attention_fwd(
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
    kernel: str = "auto",
) -> tuple[Tensor, Tensor]:
    """Fused windowed attention forward (csrc/cuda/windowed_attention_fwd.cu).

    With ``kernel="auto"``, windows of 32 expected keys or more (``T * window**2 >= 32 *
    n_cells``) with bf16/fp16 inputs run the tiled tensor-core kernel
    (windowed_attention_fwd_tiled.cu), smaller ones the warp-level kernel
    (csrc/cuda/layout.h ``large_windows``); ``"warp"`` or ``"tiled"`` forces one (tests and
    benchmarks; ``"tiled"`` is an error where the tiled kernel does not support the inputs).

    Args:
        q, k, v: (T, H, C) float64/float32/float16/bfloat16, C <= 256.
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.
        kernel: "auto", "warp" or "tiled".

    Returns:
        out (T, H, C) q.dtype and lse (T, H) float32 (float64 for float64 inputs).
    """
    return torch.ops.crossdepth_ops.cuda_windowed_attention_fwd(
        q, k, v, cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image,
        float(scale), kernel,
    )


def windowed_attention_bwd(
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
    kernel: str = "auto",
) -> tuple[Tensor, Tensor, Tensor]:
    """Fused windowed attention backward, no atomics (csrc/cuda/windowed_attention_bwd.cu).

    The kernel choice as the forward's (the tiled backward: bf16/fp16, C <= 64).

    Args:
        grad_out, q, k, v, out: (T, H, C) one dtype; lse: (T, H) as the forward returned it.
        cell, image_id, order: (T,) int64; offsets: (n_cells + 1,) int64.
        kernel: "auto", "warp" or "tiled".

    Returns:
        dq, dk, dv (T, H, C) q.dtype.
    """
    return torch.ops.crossdepth_ops.cuda_windowed_attention_bwd(
        grad_out, q, k, v, out, lse, cell, image_id, order, offsets, n_theta, n_h, window,
        exclude_same_image, float(scale), kernel,
    )
