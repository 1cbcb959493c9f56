"""Depth metrics: the standard error/accuracy set and the surround-view Depth Cons [m].

Conventions follow monodepth2-style evaluation: pixels count when their ground truth lies in
(min_depth, max_depth) and is finite, predictions are clamped to the same range (bounded
below by 1e-3 so logarithms stay finite), errors are averaged per image and then over the
images that have valid pixels. Evaluation ranges: DDAD 0-200 m, nuScenes 0-80 m
(``EVAL_RANGES``), or any user-set range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from crossdepth_ops.geometry import lift_depth

__all__ = [
    "EVAL_RANGES",
    "a1",
    "a2",
    "a3",
    "abs_rel",
    "compute_depth_metrics",
    "delta_accuracy",
    "depth_consistency",
    "rmse",
    "rmse_log",
    "sq_rel",
]

EVAL_RANGES: dict[str, tuple[float, float]] = {"ddad": (0.0, 200.0), "nuscenes": (0.0, 80.0)}
_MIN_PRED = 1e-3


def abs_rel(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """mean(|pred - gt| / gt) over the given (already masked) depths; 0-dim tensor."""
    return ((pred - gt).abs() / gt).mean()


def sq_rel(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """mean((pred - gt)^2 / gt)."""
    return ((pred - gt) ** 2 / gt).mean()


def rmse(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """sqrt(mean((pred - gt)^2)), metres."""
    return ((pred - gt) ** 2).mean().sqrt()


def rmse_log(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """sqrt(mean((log pred - log gt)^2))."""
    return ((pred.log() - gt.log()) ** 2).mean().sqrt()


def delta_accuracy(pred: torch.Tensor, gt: torch.Tensor, k: int) -> torch.Tensor:
    """Fraction of pixels with max(pred / gt, gt / pred) < 1.25 ** k."""
    ratio = torch.maximum(pred / gt, gt / pred)
    return (ratio < 1.25**k).to(pred.dtype).mean()


def a1(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """delta < 1.25."""
    return delta_accuracy(pred, gt, 1)


def a2(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """delta < 1.25^2."""
    return delta_accuracy(pred, gt, 2)


def a3(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """delta < 1.25^3."""
    return delta_accuracy(pred, gt, 3)


def _median(x: torch.Tensor) -> torch.Tensor:
    """Median of a non-empty 1-D tensor: the mean of the two middle values for an even count,
    as numpy's (torch.median returns the lower one)."""
    s = x.sort().values
    n = s.numel()
    return (s[(n - 1) // 2] + s[n // 2]) / 2


_METRICS = {
    "abs_rel": abs_rel,
    "sq_rel": sq_rel,
    "rmse": rmse,
    "rmse_log": rmse_log,
    "a1": a1,
    "a2": a2,
    "a3": a3,
}


def _check_depth_pair(pred: object, gt: object) -> None:
    for name, t in (("pred", pred), ("gt", gt)):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise TypeError(
                f"{name} must be a floating torch.Tensor, got {getattr(t, 'dtype', t)!r}"
            )
    if pred.shape != gt.shape or pred.dim() < 2:
        raise ValueError(
            f"pred and gt must have the same shape (..., H, W), got {tuple(pred.shape)} "
            f"and {tuple(gt.shape)}"
        )


def compute_depth_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    *,
    min_depth: float = 0.0,
    max_depth: float = 80.0,
    median_scaling: bool = False,
    mask: torch.Tensor | None = None,
) -> dict[str, float]:
    """abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3 over a batch of depth maps.

    Args:
        pred: (..., H, W) floating predicted depth; every (H, W) slice is one image.
        gt: (..., H, W) ground truth of the same shape; pixels outside
            (min_depth, max_depth), NaN or Inf (e.g. 0 where a LiDAR has no return) are
            left out.
        min_depth, max_depth: evaluation range (``EVAL_RANGES``: DDAD 0-200, nuScenes 0-80).
        median_scaling: scale each image's prediction by median(gt) / median(pred) over its
            valid pixels first (for scale-ambiguous models); an even count's median is the
            mean of its two middle values, as numpy's.
        mask: optional (..., H, W) bool, further pixels to keep (e.g. self-occlusion masks).

    Returns:
        dict metric name -> float, the mean over images with at least one valid pixel of each
        image's metric; NaN for every metric when no image has one. Computed in float64.
    """
    _check_depth_pair(pred, gt)
    if not min_depth < max_depth:
        raise ValueError(f"need min_depth < max_depth, got {min_depth} and {max_depth}")
    pred = pred.detach().double().reshape(-1, *pred.shape[-2:])
    gt = gt.detach().double().reshape(pred.shape)
    valid = torch.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.numel() != gt.numel():
            raise ValueError(
                f"mask must be a tensor of pred's shape, got {tuple(getattr(mask, 'shape', ()))}"
            )
        valid &= mask.reshape(gt.shape).to(torch.bool)
    totals = dict.fromkeys(_METRICS, 0.0)
    images = 0
    for p, g, m in zip(pred, gt, valid, strict=True):
        if not m.any():
            continue
        p, g = p[m], g[m]
        if median_scaling:
            p = p * (_median(g) / _median(p))
        p = p.clamp(max(min_depth, _MIN_PRED), max_depth)
        for name, fn in _METRICS.items():
            totals[name] += fn(p, g).item()
        images += 1
    return {name: (v / images if images else math.nan) for name, v in totals.items()}


def _ring_neighbours(n: int) -> list[list[int]]:
    return [sorted({(i - 1) % n, (i + 1) % n} - {i}) for i in range(n)]


def depth_consistency(
    depth: torch.Tensor,
    ref_depth: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    *,
    neighbours: Sequence[Sequence[int]] | None = None,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
) -> dict[str, float | list[float] | int | list[int]]:
    r"""Depth Cons [m]: how well overlapping images agree on the distance of shared points.

    For every pixel p of image i with a valid reference depth and every neighbour j of i,
    the reference point X = lift(ref_depth_i, p) is projected into camera j; when it lies in
    front of j (z > 0) and inside its image, q is the pixel it falls in (pixel (u, v) covers
    [u, u + 1) x [v, v + 1), centre (u + 0.5, v + 0.5), as in ``geometry``) and

        e = || lift(depth_i, p) || - || lift(depth_j, q) ||      (distances to the ego origin)

    Pairs are pooled over the batch; both directions (i -> j and j -> i) count.

    Args:
        depth: (B, N, H, W) floating predicted z-depth.
        ref_depth: (B, N, H, W) floating reference z-depth that finds the correspondences
            (ground truth, or a prediction); pixels outside (min_depth, max_depth), NaN or Inf
            are skipped.
        intrinsics: (B, N, 3, 3) floating pixel intrinsics of the (H, W) images.
        cam_to_ego: (B, N, 4, 4) floating camera-to-ego extrinsics.
        neighbours: neighbours[i] lists the images compared with image i; default the ring
            (i - 1, i + 1 mod N), as for a surround rig ordered by yaw.
        min_depth, max_depth: valid range of ``ref_depth``.

    Returns:
        dict with "mean_abs" (mean |e|, metres), "rmse" (sqrt(mean e^2)), "count" (pairs), and
        the same per camera i ("mean_abs_per_camera", "rmse_per_camera", "count_per_camera",
        lists of length N). NaN where there is no pair.
    """
    for name, t in (
        ("depth", depth),
        ("ref_depth", ref_depth),
        ("intrinsics", intrinsics),
        ("cam_to_ego", cam_to_ego),
    ):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise TypeError(
                f"{name} must be a floating torch.Tensor, got {getattr(t, 'dtype', t)!r}"
            )
    if depth.dim() != 4:
        raise ValueError(f"depth must have shape (B, N, H, W), got {tuple(depth.shape)}")
    b, n, h, w = depth.shape
    if ref_depth.shape != depth.shape:
        raise ValueError(
            f"ref_depth must have depth's shape {(b, n, h, w)}, got {tuple(ref_depth.shape)}"
        )
    if neighbours is None:
        neighbours = _ring_neighbours(n)
    if len(neighbours) != n or any(
        not 0 <= j < n or j == i for i, js in enumerate(neighbours) for j in js
    ):
        raise ValueError(
            f"neighbours must list, for each of the {n} images, other image indices in [0, {n}), "
            f"got {neighbours}"
        )
    # lift_depth checks the camera shapes; patch 1 makes its tokens the pixels.
    origin = depth.new_zeros(3, dtype=torch.float64)
    k64, t64 = intrinsics.double(), cam_to_ego.double()
    ref_points = lift_depth(ref_depth.double(), k64, t64, 1, origin=origin)  # (B, N, H, W, 3)
    dist = lift_depth(depth.double(), k64, t64, 1, origin=origin).norm(dim=-1)  # (B, N, H, W)
    ref_ok = torch.isfinite(ref_depth) & (ref_depth > min_depth) & (ref_depth < max_depth)
    ego_to_cam = torch.linalg.inv(t64)

    abs_sum = [0.0] * n
    sq_sum = [0.0] * n
    count = [0] * n
    batch = torch.arange(b, device=depth.device)[:, None, None].expand(b, h, w)
    for i in range(n):
        for j in neighbours[i]:
            x = ref_points[:, i]
            cam = torch.einsum("bij,bhwj->bhwi", ego_to_cam[:, j, :3, :3], x)
            cam = cam + ego_to_cam[:, j, None, None, :3, 3]
            pix = torch.einsum("bij,bhwj->bhwi", k64[:, j], cam)
            z = cam[..., 2]
            in_front = z > 1e-6
            safe_z = torch.where(in_front, z, torch.ones_like(z))
            col = torch.floor(pix[..., 0] / safe_z)
            row = torch.floor(pix[..., 1] / safe_z)
            ok = ref_ok[:, i] & in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            if not ok.any():
                continue
            other = dist[:, j][batch[ok], row[ok].long(), col[ok].long()]
            err = dist[:, i][ok] - other
            abs_sum[i] += err.abs().sum().item()
            sq_sum[i] += (err**2).sum().item()
            count[i] += int(ok.sum().item())

    def _mean(total: float, c: int) -> float:
        return total / c if c else math.nan

    total = sum(count)
    return {
        "mean_abs": _mean(sum(abs_sum), total),
        "rmse": math.sqrt(_mean(sum(sq_sum), total)),
        "count": total,
        "mean_abs_per_camera": [_mean(a, c) for a, c in zip(abs_sum, count, strict=True)],
        "rmse_per_camera": [math.sqrt(_mean(s, c)) for s, c in zip(sq_sum, count, strict=True)],
        "count_per_camera": count,
    }
