"""The public functions of docs/spec.md section 6: check, resolve the backend, call the op.

Each public function checks its arguments (crossdepth_ops.checks), resolves the backend
(crossdepth_ops.ops.registry) and calls the ``crossdepth_ops::`` operators
(crossdepth_ops.ops.custom_ops): one path in eager mode, under torch.compile and
torch.export. Nothing here reads a device value on the host, except where a docstring says
so (``frame_id`` without ``n_frames``, and ``window_neighbors``' list size).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from . import checks
from .grid import CylinderGrid, pack_point_maps
from .ops.custom_ops import (
    WindowedAttention,
    bucket_sort_op,
    cylinder_bin_op,
    window_neighbors_op,
    windowed_attention_fwd_op,
)
from .ops.registry import ATTENTION_SUPPORT, resolve_backend

# Inputs autocast casts to its dtype (float64 stays float64, as in torch's own autocast).
_AUTOCAST_ELIGIBLE = (torch.float16, torch.bfloat16, torch.float32)


def _frame_count(frame_id: Tensor | None, n_frames: int | None) -> int:
    if n_frames is not None:
        return checks.check_int("n_frames", n_frames, 1)
    if frame_id is None or frame_id.numel() == 0:
        return 1
    if frame_id.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        raise RuntimeError(
            "n_frames: frame_id without n_frames reads max(frame_id) + 1 on the host, which "
            "a CUDA graph capture cannot do; pass n_frames= (the number of frames)"
        )
    return int(frame_id.max()) + 1  # the one documented host read of the grid build


def _binning_inputs(points, frame_id, valid, n_theta, n_h, h_range, n_frames):
    points = checks.check_points(points)
    n_tokens, device = points.shape[0], points.device
    checks.check_int("n_theta", n_theta, 1)
    checks.check_int("n_h", n_h, 1)
    if frame_id is not None:
        frame_id = checks.check_ids("frame_id", frame_id, n_tokens, device)
    # Before frame_id's default: without frame ids there is one frame, and nothing to read.
    n_frames = _frame_count(frame_id, n_frames)
    if frame_id is None:
        frame_id = torch.zeros(n_tokens, dtype=torch.int64, device=device)
    else:
        checks.check_frame_ids(frame_id, n_frames)
    if valid is None:
        valid = torch.ones(n_tokens, dtype=torch.bool, device=device)
    else:
        valid = checks.check_valid(valid, n_tokens, device)
    if h_range is not None:
        h_range = checks.check_h_range(h_range, n_frames, points.dtype, device)
    return points, frame_id, valid, h_range, n_frames


def cylinder_bin(
    points: Tensor,
    *,
    frame_id: Tensor | None = None,
    valid: Tensor | None = None,
    n_theta: int = 360,
    n_h: int = 128,
    h_range: Tensor | None = None,
    n_frames: int | None = None,
    backend: str = "auto",
) -> tuple[Tensor, Tensor]:
    """Bin tokens onto the cylinder grid around the rig (docs/spec.md section 1).

    theta = atan2(y, x), h = z / rho, rho = sqrt(x^2 + y^2);
    u = floor((theta + pi) n_theta / (2 pi)) mod n_theta,
    v = clamp(floor((h - h_min[f]) / (h_max[f] - h_min[f]) n_h), 0, n_h - 1),
    cell = (f n_h + v) n_theta + u. Tokens with valid False, a NaN/Inf coordinate or
    rho <= 1e-6 get cell -1.

    Args:
        points: (T, 3) float, rig frame (x forward, y left, z up), metres.
        frame_id: (T,) int in [0, n_frames), default all 0.
        valid: (T,) bool, default all True.
        n_theta, n_h: grid columns (angle, wraps) and rows (height).
        h_range: (n_frames, 2) or (2,) fixed (h_min, h_max); default per frame from the data.
        n_frames: number of frames F; default 1 without frame_id, else max(frame_id) + 1,
            the one host read of the grid build (a RuntimeError under CUDA graph capture:
            pass n_frames there).
        backend: "auto", "cuda", "triton", "warp" or "torch".

    Returns:
        cell (T,) int64 and h_range (F, 2) in the binning dtype (float32 for half points);
        a frame without valid tokens reports (0, 0).
    """
    points, frame_id, valid, h_range, n_frames = _binning_inputs(
        points, frame_id, valid, n_theta, n_h, h_range, n_frames
    )
    name = resolve_backend(backend, points.device)
    return cylinder_bin_op(points, frame_id, valid, h_range, n_frames, n_theta, n_h, name)


def bucket_sort(
    cell: Tensor, n_cells: int, *, return_max_occupancy: bool = False, backend: str = "auto"
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """Stable sort of tokens by cell (docs/spec.md section 2).

    Args:
        cell: (T,) int, -1 (invalid) or in [0, n_cells).
        n_cells: number of cells.
        return_max_occupancy: also return the largest cell population as a 0-dim device
            tensor (K_max; never read on the host).

    Returns:
        order (T,) int64: sorted position -> token index, valid tokens by (cell, index), then
        the invalid ones by index; offsets (n_cells + 1,) int64: cell c holds
        order[offsets[c]:offsets[c + 1]], offsets[-1] = number of valid tokens.
    """
    checks.check_int("n_cells", n_cells, 1)
    cell = checks.check_cell(cell, n_cells)
    name = resolve_backend(backend, cell.device)
    order, offsets, max_occupancy = bucket_sort_op(cell, n_cells, name)
    if return_max_occupancy:
        return order, offsets, max_occupancy
    return order, offsets


def build_grid(
    points: Tensor,
    image_id: Tensor | None = None,
    *,
    frame_id: Tensor | None = None,
    valid: Tensor | None = None,
    n_theta: int = 360,
    n_h: int = 128,
    window: int = 5,
    h_range: Tensor | None = None,
    n_frames: int | None = None,
    exclude_same_image: bool = True,
    backend: str = "auto",
) -> CylinderGrid:
    """Bin and bucket-sort the tokens of a frame batch once, for every layer and head.

    Args:
        points: (T, 3) packed tokens with ``image_id`` (T,), or (B, N, Hp, Wp, 3) point maps
            with ``image_id=None``: then tokens are packed in (b, n, i, j) order with
            image_id = n, frame_id = b and n_frames = B.
        image_id: (T,) int camera index of each token.
        frame_id, valid, n_theta, n_h, h_range, n_frames: as in :func:`cylinder_bin`
            (``valid`` may be (B, N, Hp, Wp) with point maps).
        window: K_W, odd >= 1.
        exclude_same_image: candidates come from other images only (the paper's rule).
        backend: "auto", "cuda", "triton", "warp" or "torch".

    Returns:
        CylinderGrid on the points' device.
    """
    checks.check_tensor("points", points)
    if points.dim() == 5 and points.shape[-1] == 3:
        if image_id is not None or frame_id is not None:
            raise ValueError(
                "image_id, frame_id: expected None with (B, N, Hp, Wp, 3) point maps "
                "(they follow from the layout)"
            )
        n_frames = points.shape[0] if n_frames is None else n_frames
        if valid is not None:
            checks.check_tensor("valid", valid)
            if valid.shape != points.shape[:4]:
                raise ValueError(
                    f"valid: expected shape {tuple(points.shape[:4])} like the point maps, "
                    f"got {tuple(valid.shape)}"
                )
            valid = valid.reshape(-1)
        points, image_id, frame_id = pack_point_maps(points)
    elif image_id is None:
        raise ValueError(
            f"image_id: expected a (T,) tensor with (T, 3) points, got None "
            f"(points {tuple(points.shape)})"
        )
    window = checks.check_window(window)
    if not isinstance(exclude_same_image, bool):
        raise TypeError(f"exclude_same_image: expected a bool, got {exclude_same_image!r}")
    points, frame_id, valid, h_range, n_frames = _binning_inputs(
        points, frame_id, valid, n_theta, n_h, h_range, n_frames
    )
    image_id = checks.check_ids("image_id", image_id, points.shape[0], points.device)
    name = resolve_backend(backend, points.device)
    cell, h_out = cylinder_bin_op(points, frame_id, valid, h_range, n_frames, n_theta, n_h, name)
    n_cells = n_frames * n_h * n_theta
    order, offsets, max_occupancy = bucket_sort_op(cell, n_cells, name)
    return CylinderGrid(
        cell=cell,
        image_id=image_id,
        frame_id=frame_id,
        order=order,
        offsets=offsets,
        max_occupancy=max_occupancy,
        h_range=h_out,
        n_theta=n_theta,
        n_h=n_h,
        window=window,
        n_frames=n_frames,
        exclude_same_image=exclude_same_image,
    )


def _check_grid(grid: object) -> CylinderGrid:
    if not isinstance(grid, CylinderGrid):
        raise TypeError(
            f"grid: expected a CylinderGrid (from build_grid), got {type(grid).__name__}"
        )
    return grid


def window_neighbors(grid: CylinderGrid, *, backend: str = "auto") -> tuple[Tensor, Tensor]:
    """Explicit candidate lists of every token, in canonical order (docs/spec.md section 3).

    Canonical order: window rows ascending, then angular offset d = -r..r (each cell at its
    first visit), then sorted position. This op reads nnz on the host (its size is
    data-dependent); the fused attention never builds these lists.

    Args:
        grid: from :func:`build_grid`.

    Returns:
        nbr_offsets (T + 1,) int64 and nbr_index (nnz,) int64: token t's candidates are
        nbr_index[nbr_offsets[t]:nbr_offsets[t + 1]].
    """
    grid = _check_grid(grid)
    name = resolve_backend(backend, grid.device)
    return window_neighbors_op(*grid.args, name)


def _autocast_dtype(device_type: str, dtype: torch.dtype) -> torch.dtype | None:
    """The dtype autocast asks for, for floating inputs of ``dtype``; None without autocast."""
    if dtype in _AUTOCAST_ELIGIBLE and torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return None


def windowed_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    grid: CylinderGrid,
    *,
    scale: float | None = None,
    return_lse: bool = False,
    backend: str = "auto",
) -> Tensor | tuple[Tensor, Tensor]:
    """Attention of every token over the other images' tokens of its window (docs/spec.md 4).

    For a valid query t with candidates S(t) and each head h:
    out[t, h] = sum_{j in S(t)} softmax_j(scale <q[t, h], k[j, h]>) v[j, h] and
    lse[t, h] = log sum_{j in S(t)} exp(scale <q[t, h], k[j, h]>). Invalid queries and empty
    candidate sets give out = 0, lse = -inf and zero gradients. Gradients flow to q, k, v;
    lse is returned without a gradient; double backward raises RuntimeError.

    Under ``torch.autocast`` for the grid's device, float16/bfloat16/float32 inputs are cast
    to the autocast dtype where the backend supports it, else to float32 (the Warp backend
    under bfloat16 autocast, for one); "auto" prefers a backend that supports it.

    Args:
        q, k, v: (T, H, C), token order of the grid; float32/float64 on every backend,
            float16/bfloat16 on cuda, triton and torch (float32 accumulation). May be
            non-contiguous.
        grid: from :func:`build_grid`, on the same device.
        scale: default C ** -0.5.
        return_lse: also return lse (T, H), float32 (float64 for float64 inputs).
        backend: "auto", "cuda", "triton", "warp" or "torch".

    Returns:
        out (T, H, C) contiguous in q's dtype (the autocast dtype under autocast), or
        (out, lse) with ``return_lse``.
    """
    grid = _check_grid(grid)
    q = checks.check_tensor("q", q)
    device = grid.device
    cast = _autocast_dtype(device.type, q.dtype)
    head_dim = q.shape[-1] if q.dim() == 3 else None
    name = resolve_backend(backend, device, dtype=cast or q.dtype, head_dim=head_dim)
    support = ATTENTION_SUPPORT[name]
    if cast is not None:
        cast = cast if cast in support.dtypes else torch.float32
        q, k, v = (t.to(cast) if isinstance(t, Tensor) else t for t in (q, k, v))
    checks.check_qkv(
        q, k, v, grid.n_tokens, device, support.dtypes, name, support.max_head_dim
    )
    if scale is None:
        scale = q.shape[-1] ** -0.5
    elif isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise TypeError(f"scale: expected a finite float or None, got {scale!r}")
    args = (q.contiguous(), k.contiguous(), v.contiguous(), *grid.args, float(scale), name)
    if torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad):
        out, lse = WindowedAttention.apply(*args)
    else:  # the same forward operator, without an autograd node nobody needs
        out, lse = windowed_attention_fwd_op(*args)
    return (out, lse) if return_lse else out
