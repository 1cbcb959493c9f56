"""cylinder_bin, pure torch (docs/spec.md section 1)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

RHO_MIN = 1e-6
DEGENERATE_RANGE = 1e-12


def _two_prod(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """a * b = p + e exactly (Dekker, without FMA: every step is its own rounded torch op).

    Valid while nothing over- or underflows (|a|, |b| in about [2^-480, 2^480] for float64).
    """
    p = a * b
    split = 134217729.0  # 2^27 + 1
    t = split * a
    a_hi = t - (t - a)
    a_lo = a - a_hi
    t = split * b
    b_hi = t - (t - b)
    b_lo = b - b_hi
    e = ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo
    return p, e


def sqrt_rn(a: Tensor) -> Tensor:
    """IEEE square root (correctly rounded), what the Warp and CUDA backends compute.

    torch.sqrt on the CPU calls MKL VML (VML_HA: error up to about 1 ulp). Where MKL takes its
    generic code path (non-Intel CPUs, e.g. AMD EPYC) that is not correctly rounded: float32
    sqrt(1 - 2^-24) gives 1.0. float32 (and narrower): the float64 square root rounded once to
    the dtype, correct for any float64 error far below 2^-50 relative (sqrt of a 24-bit number
    is never that close to a 24-bit midpoint). float64: Tuckerman's rounding test, r is
    RN(sqrt(a)) iff pred(r) * r < a <= r * succ(r), with exact products; each step moves r
    by one ulp toward the correctly rounded root (two steps: up to 2 ulps of error). On other
    devices torch.sqrt itself.

    Args:
        a: (...) float tensor.

    Returns:
        (...) a's dtype: RN(sqrt(a)); NaN for a < 0 or NaN, inf for inf, -0 for -0.
    """
    if a.device.type != "cpu":  # CUDA's sqrt is correctly rounded
        return torch.sqrt(a)
    if a.dtype != torch.float64:
        return torch.sqrt(a.double()).to(a.dtype)
    # scale by 2^(+-1000) (exact) so that the products below neither over- nor underflow
    small = a < 2.0**-900
    large = a > 2.0**900
    s = torch.where(small, a * 2.0**1000, torch.where(large, a * 2.0**-1000, a))
    r = torch.sqrt(s)
    inf = torch.tensor(math.inf, dtype=s.dtype, device=s.device)
    fix = torch.isfinite(s) & (s > 0)
    for _ in range(2):
        up = torch.nextafter(r, inf)
        down = torch.nextafter(r, torch.zeros_like(r))
        p, e = _two_prod(r, up)
        go_up = (s - p) > e  # s > r * up
        p, e = _two_prod(down, r)
        go_down = (s - p) <= e  # s <= down * r
        r = torch.where(fix & go_up, up, torch.where(fix & go_down, down, r))
    return torch.where(small, r * 2.0**-500, torch.where(large, r * 2.0**500, r))


def cylinder_radius(points: Tensor) -> Tensor:
    """(T,) rho = sqrt(x^2 + y^2), correctly rounded (sqrt_rn), in the points' dtype.

    Args:
        points: (T, 3) float32/float64, rig frame.
    """
    x, y = points[:, 0], points[:, 1]
    return sqrt_rn(x * x + y * y)


def token_validity(points: Tensor, valid: Tensor, rho: Tensor) -> Tensor:
    """(T,) bool: the caller's mask and finite coordinates and rho > 1e-6.

    Args:
        points: (T, 3) float32/float64.
        valid: (T,) bool.
        rho: (T,) cylinder_radius(points).
    """
    finite = torch.isfinite(points).all(dim=1)
    return valid & finite & (rho > RHO_MIN)


def cylinder_coordinates(points: Tensor, rho: Tensor) -> tuple[Tensor, Tensor]:
    """Central projection onto the unit cylinder.

    Args:
        points: (T, 3) float32/float64, rig frame.
        rho: (T,) cylinder_radius(points).

    Returns:
        theta (T,) = atan2(y, x) in [-pi, pi] and h (T,) = z / rho, in the points' dtype
        (NaN/Inf where the token is invalid).
    """
    return torch.atan2(points[:, 1], points[:, 0]), points[:, 2] / rho


def frame_h_range(h: Tensor, ok: Tensor, frame_id: Tensor, n_frames: int) -> Tensor:
    """Per-frame (h_min, h_max) over the valid tokens; (0, 0) for a frame without any.

    Args:
        h: (T,) float; ok: (T,) bool; frame_id: (T,) int64 in [0, n_frames).

    Returns:
        (n_frames, 2) in h's dtype. min/max are exact, so the result is deterministic.
    """
    # Python scalars, not torch.tensor(...): a host-to-device copy would break CUDA graph
    # capture and count as a synchronisation.
    h_lo = torch.where(ok, h, math.inf)
    h_hi = torch.where(ok, h, -math.inf)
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
    rho = cylinder_radius(points)  # once: sqrt_rn is several ops on the CPU
    ok = token_validity(points, valid, rho)
    theta, h = cylinder_coordinates(points, rho)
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
