"""cylinder_bin, pure torch (SPEC.md section 1)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

RHO_MIN = 1e-6
DEGENERATE_RANGE = 1e-12


def token_validity(points: Tensor, valid: Tensor) -> Tensor:
    """(T,) bool: the caller's mask and finite coordinates and rho > 1e-6.

    Args:
        points: (T, 3) float32/float64.
        valid: (T,) bool.
    """
    finite = torch.isfinite(points).all(dim=1)
    rho = torch.sqrt(points[:, 0] * points[:, 0] + points[:, 1] * points[:, 1])
    return valid & finite & (rho > RHO_MIN)


def cylinder_coordinates(points: Tensor) -> tuple[Tensor, Tensor]:
    """Central projection onto the unit cylinder.

    Args:
        points: (T, 3) float32/float64, rig frame.

    Returns:
        theta (T,) = atan2(y, x) in [-pi, pi] and h (T,) = z / rho, in the points' dtype
        (NaN/Inf where the token is invalid).
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    rho = torch.sqrt(x * x + y * y)
    return torch.atan2(y, x), z / rho


def frame_h_range(h: Tensor, ok: Tensor, frame_id: Tensor, n_frames: int) -> Tensor:
    """Per-frame (h_min, h_max) over the valid tokens; (0, 0) for a frame without any.

    Args:
        h: (T,) float; ok: (T,) bool; frame_id: (T,) int64 in [0, n_frames).

    Returns:
        (n_frames, 2) in h's dtype. min/max are exact, so the result is deterministic.
    """
    inf = torch.tensor(float("inf"), dtype=h.dtype, device=h.device)
    h_lo = torch.where(ok, h, inf)
    h_hi = torch.where(ok, h, -inf)
    lo = torch.full((n_frames,), float("inf"), dtype=h.dtype, device=h.device)
    hi = torch.full((n_frames,), float("-inf"), dtype=h.dtype, device=h.device)
    lo = lo.scatter_reduce(0, frame_id, h_lo, reduce="amin", include_self=True)
    hi = hi.scatter_reduce(0, frame_id, h_hi, reduce="amax", include_self=True)
    empty = lo > hi
    zero = torch.zeros((), dtype=h.dtype, device=h.device)
    return torch.stack([torch.where(empty, zero, lo), torch.where(empty, zero, hi)], dim=1)


def cylinder_bin(
    points: Tensor,
    frame_id: Tensor,
    valid: Tensor,
    h_range: Tensor | None,
    n_frames: int,
    n_theta: int,
    n_h: int,
) -> tuple[Tensor, Tensor]:
    """Cell of every token on the (n_frames, n_h, n_theta) cylinder grid.

    Args:
        points: (T, 3) float32/float64.
        frame_id: (T,) int64 in [0, n_frames).
        valid: (T,) bool.
        h_range: (n_frames, 2) points.dtype or None (computed per frame).
        n_frames, n_theta, n_h: grid size.

    Returns:
        cell (T,) int64 (-1 for invalid tokens) and h_range (n_frames, 2) points.dtype.
    """
    ok = token_validity(points, valid)
    theta, h = cylinder_coordinates(points)
    if h_range is None:
        h_range = frame_h_range(h, ok, frame_id, n_frames)
    h_min = h_range[frame_id, 0]
    h_max = h_range[frame_id, 1]
    # Python floats times a tensor round the constants to the points' dtype first: every
    # backend uses the same rounded constants, so cells agree bit for bit.
    u_cont = (theta + math.pi) * (n_theta / (2.0 * math.pi))
    span = h_max - h_min
    v_cont = (h - h_min) / span * float(n_h)
    degenerate = span <= DEGENERATE_RANGE
    zero = torch.zeros((), dtype=points.dtype, device=points.device)
    u_cont = torch.where(ok, u_cont, zero)
    # A NaN v_cont (an infinite h, or a NaN in a given h_range) lands in row 0, as in the
    # kernels; converting NaN to int64 would be undefined.
    v_cont = torch.where(ok & ~degenerate & ~torch.isnan(v_cont), v_cont, zero)
    u = torch.remainder(torch.floor(u_cont).to(torch.int64), n_theta)
    v = torch.floor(v_cont).clamp(0, n_h - 1).to(torch.int64)
    cell = (frame_id * n_h + v) * n_theta + u
    cell = torch.where(ok, cell, torch.full_like(cell, -1))
    return cell, h_range
