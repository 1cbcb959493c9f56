"""Argument checks at the public boundary; kernels assume what these establish.

Every failure raises ValueError (wrong shape, value or device) or TypeError (wrong type or
dtype) naming the argument, what was expected and what was given. Bad *values* in
``points`` (NaN, Inf, rho ~ 0) are not errors: they make invalid tokens.

Value checks on ids (negative, >= n_frames) read the tensor, so they run for CPU tensors
only: on CUDA they would synchronise with the host, which the pipeline never does. CUDA
kernels treat such tokens as invalid instead of indexing out of bounds. They are skipped
while torch.compile traces, too (a data-dependent branch would break the graph).
"""

from __future__ import annotations

import torch
from torch import Tensor

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
INT_DTYPES = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)


def _reads_values(t: Tensor) -> bool:
    """Whether a value check may read ``t`` (see the module docstring)."""
    return t.device.type == "cpu" and t.numel() > 0 and not torch.compiler.is_compiling()


def _describe(t: Tensor) -> str:
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def check_tensor(name: str, t: object) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    return t


def check_int(name: str, value: object, minimum: int = 1) -> int:
    """A Python int >= minimum (bools are rejected); a symbolic int (a shape under
    torch.export or torch.compile with dynamic shapes) is accepted as well."""
    if isinstance(value, bool) or not isinstance(value, (int, torch.SymInt)):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value


def check_window(window: object) -> int:
    window = check_int("window", window, 1)
    if window % 2 == 0:
        raise ValueError(f"window: expected an odd int >= 1, got {window}")
    return window


def check_points(points: object) -> Tensor:
    """(T, 3) float points; half precision is binned in float32. Returns contiguous."""
    points = check_tensor("points", points)
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (T, 3), got {_describe(points)}")
    if points.dtype not in FLOAT_DTYPES:
        raise TypeError(f"points: expected a floating dtype {FLOAT_DTYPES}, got {points.dtype}")
    if points.dtype in (torch.float16, torch.bfloat16):
        points = points.float()
    return points.contiguous()


def _check_device(name: str, t: Tensor, device: torch.device) -> None:
    if t.device != device:
        raise ValueError(f"{name}: expected a tensor on {device} (like points), got {t.device}")


def check_ids(name: str, ids: object, n_tokens: int, device: torch.device) -> Tensor:
    """(T,) integer ids -> contiguous int64; negative values are rejected on CPU."""
    ids = check_tensor(name, ids)
    if ids.dim() != 1 or ids.shape[0] != n_tokens:
        raise ValueError(f"{name}: expected shape ({n_tokens},), got {_describe(ids)}")
    if ids.dtype not in INT_DTYPES:
        raise TypeError(f"{name}: expected an integer dtype, got {ids.dtype}")
    _check_device(name, ids, device)
    ids = ids.to(torch.int64).contiguous()
    if _reads_values(ids) and int(ids.min()) < 0:
        raise ValueError(f"{name}: expected values >= 0, got min {int(ids.min())}")
    return ids


def check_frame_ids(frame_id: Tensor, n_frames: int) -> None:
    """frame_id < n_frames (CPU tensors; see the module docstring)."""
    if _reads_values(frame_id) and int(frame_id.max()) >= n_frames:
        raise ValueError(
            f"frame_id: expected values < n_frames = {n_frames}, got max {int(frame_id.max())}"
        )


def check_valid(valid: object, n_tokens: int, device: torch.device) -> Tensor:
    valid = check_tensor("valid", valid)
    if valid.dim() != 1 or valid.shape[0] != n_tokens:
        raise ValueError(f"valid: expected shape ({n_tokens},), got {_describe(valid)}")
    if valid.dtype != torch.bool:
        raise TypeError(f"valid: expected dtype torch.bool, got {valid.dtype}")
    _check_device("valid", valid, device)
    return valid.contiguous()


def check_h_range(h_range: object, n_frames: int, dtype: torch.dtype, device) -> Tensor:
    """(n_frames, 2) or (2,) -> (n_frames, 2) in the binning dtype."""
    h_range = check_tensor("h_range", h_range)
    if h_range.shape == (2,):
        h_range = h_range.expand(n_frames, 2)
    if h_range.shape != (n_frames, 2):
        raise ValueError(
            f"h_range: expected shape ({n_frames}, 2) or (2,), got {_describe(h_range)}"
        )
    if h_range.dtype not in FLOAT_DTYPES:
        raise TypeError(f"h_range: expected a floating dtype, got {h_range.dtype}")
    _check_device("h_range", h_range, device)
    return h_range.to(dtype).contiguous()


def check_cell(cell: object, n_cells: int) -> Tensor:
    """(T,) integer cells in [-1, n_cells) -> contiguous int64."""
    cell = check_tensor("cell", cell)
    if cell.dim() != 1:
        raise ValueError(f"cell: expected shape (T,), got {_describe(cell)}")
    if cell.dtype not in INT_DTYPES:
        raise TypeError(f"cell: expected an integer dtype, got {cell.dtype}")
    cell = cell.to(torch.int64).contiguous()
    if _reads_values(cell):
        lo, hi = int(cell.min()), int(cell.max())
        if lo < -1 or hi >= n_cells:
            raise ValueError(f"cell: expected values in [-1, {n_cells}), got [{lo}, {hi}]")
    return cell


def check_qkv(q: object, k: object, v: object, n_tokens: int, device: torch.device,
              dtypes: tuple[torch.dtype, ...], backend: str,
              max_head_dim: int | None = None) -> None:
    """q, k, v: (T, H, C), one shape, one dtype among ``dtypes``, C <= ``max_head_dim`` (None:
    any), on the grid's device."""
    for name, t in (("q", q), ("k", k), ("v", v)):
        t = check_tensor(name, t)
        if t.dim() != 3:
            raise ValueError(f"{name}: expected shape (T, H, C), got {_describe(t)}")
        if t.shape[0] != n_tokens:
            raise ValueError(
                f"{name}: expected T = {n_tokens} tokens (the grid's), got {_describe(t)}"
            )
        if t.device != device:
            raise ValueError(f"{name}: expected a tensor on {device} (the grid's), got {t.device}")
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(
            f"k, v: expected the shape of q {tuple(q.shape)}, "
            f"got {tuple(k.shape)}, {tuple(v.shape)}"
        )
    if k.dtype != q.dtype or v.dtype != q.dtype:
        raise TypeError(f"q, k, v: expected one dtype, got {q.dtype}, {k.dtype}, {v.dtype}")
    if q.dtype not in dtypes:
        raise TypeError(f"q: the {backend!r} backend supports dtypes {dtypes}, got {q.dtype}")
    if max_head_dim is not None and q.shape[-1] > max_head_dim:
        raise ValueError(
            f"q: the {backend!r} backend supports head dims C <= {max_head_dim}, "
            f"got C = {q.shape[-1]} (backend='torch' has no limit)"
        )
