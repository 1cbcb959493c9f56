"""Self-supervised surround-view depth losses: photometric reprojection and smoothness.

The target view (camera n at frame t) is reconstructed from source views by inverse warping
with the predicted target depth:

- temporal: the same camera at adjacent frames, through the ego motion;
- spatial: the neighbouring cameras n - 1 and n + 1 at frame t, through the known extrinsics;
- spatio-temporal: the neighbouring cameras at adjacent frames, through both.

Each family takes the per-pixel minimum of the photometric error over its sources; samples
that leave the source image or land behind its camera are invalid, and pixels a given mask
(the ego vehicle's own body, "self-occlusion") removes take no part. The temporal family
also auto-masks: a pixel whose error against an unwarped source is already lower than
against every warped one (a static scene, a car moving with the ego) is dropped.

total = temporal + lambda_sp spatial + lambda_spt spatio_temporal + lambda_sm smoothness with
lambda_sp = 0.03, lambda_spt = 0.1, lambda_sm = 0.1. The paper's DCCL and MVRCL terms (weights
1e-3 and 0.2) are not implemented here: their definitions are not specified in this package's
sources.

SSIM and the edge-aware smoothness come from kornia. The warp is written here because
``kornia.geometry.depth.warp_frame_depth`` takes one camera matrix for both views, while a
spatial pair has two different cameras, and it does not return the validity of the samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.losses import inverse_depth_smoothness_loss
from kornia.metrics import ssim

__all__ = [
    "ALPHA",
    "LossWeights",
    "inverse_warp",
    "min_reprojection",
    "photometric_error",
    "relative_pose",
    "smoothness_loss",
    "surround_losses",
    "total_loss",
]

#: weight of the SSIM term in the photometric error.
ALPHA = 0.85


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms beside the temporal reprojection loss (which has weight 1)."""

    spatial: float = 0.03
    spatio_temporal: float = 0.1
    smoothness: float = 0.1


def _check_image(name: str, t: torch.Tensor, channels: int | None = None) -> None:
    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        raise TypeError(f"{name} must be a floating torch.Tensor, got {type(t).__name__}")
    if t.dim() != 4 or (channels is not None and t.shape[1] != channels):
        c = "C" if channels is None else channels
        raise ValueError(f"{name} must have shape (B, {c}, H, W), got {tuple(t.shape)}")


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA, window: int = 3
) -> torch.Tensor:
    """Per-pixel pe = alpha / 2 (1 - SSIM) + (1 - alpha) |pred - target|, channel mean.

    Args:
        pred, target: (B, C, H, W) images in [0, 1].
        alpha: weight of the SSIM term.
        window: side of SSIM's Gaussian window (kornia, sigma 1.5, reflected borders).

    Returns:
        (B, 1, H, W) error, >= 0 for images in [0, 1].
    """
    _check_image("pred", pred)
    _check_image("target", target)
    if pred.shape != target.shape:
        raise ValueError(
            f"pred and target must have the same shape, got {tuple(pred.shape)} "
            f"and {tuple(target.shape)}"
        )
    l1 = (pred - target).abs().mean(1, keepdim=True)
    dssim = (1.0 - ssim(pred, target, window, max_val=1.0)).mean(1, keepdim=True)
    return alpha / 2.0 * dssim + (1.0 - alpha) * l1


def relative_pose(
    target_cam_to_ego: torch.Tensor,
    source_cam_to_ego: torch.Tensor,
    ego_motion: torch.Tensor | None = None,
) -> torch.Tensor:
    """Target-camera -> source-camera transform of a rig.

    Args:
        target_cam_to_ego, source_cam_to_ego: (..., 4, 4) extrinsics of the two cameras.
        ego_motion: (..., 4, 4) target-frame ego -> source-frame ego transform
            (``inv(ego_to_world[source]) @ ego_to_world[target]``); None for the same frame.

    Returns:
        (..., 4, 4) ``inv(source_cam_to_ego) @ ego_motion @ target_cam_to_ego``.
    """
    rel = target_cam_to_ego if ego_motion is None else ego_motion @ target_cam_to_ego
    return torch.linalg.inv(source_cam_to_ego) @ rel


def inverse_warp(
    source: torch.Tensor,
    depth: torch.Tensor,
    target_intrinsics: torch.Tensor,
    source_intrinsics: torch.Tensor,
    target_to_source: torch.Tensor,
    min_z: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample a source image into the target view using the target's depth.

    Pixel (i, j) of the target (centre (j + 0.5, i + 0.5)) is lifted with its depth, moved
    into the source camera and projected; the source is sampled there bilinearly
    (``grid_sample``, align_corners=False, which puts pixel centres at the same places).

    Args:
        source: (B, C, H_s, W_s) source image.
        depth: (B, 1, H, W) target z-depth, positive.
        target_intrinsics: (B, 3, 3) pixel intrinsics of the target image.
        source_intrinsics: (B, 3, 3) pixel intrinsics of the source image.
        target_to_source: (B, 4, 4) target-camera -> source-camera transform.
        min_z: projections with a source z below this are invalid.

    Returns:
        warped (B, C, H, W) and valid (B, 1, H, W) bool: the sample lies in front of the
        source camera and inside the source image.
    """
    _check_image("source", source)
    _check_image("depth", depth, 1)
    b, _, h, w = depth.shape
    for name, t, shape in (
        ("target_intrinsics", target_intrinsics, (b, 3, 3)),
        ("source_intrinsics", source_intrinsics, (b, 3, 3)),
        ("target_to_source", target_to_source, (b, 4, 4)),
    ):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if source.shape[0] != b:
        raise ValueError(f"source must have batch {b} like depth, got {source.shape[0]}")
    hs, ws = source.shape[-2:]
    # The geometry runs in at least float32: bf16 (autocast) pixel coordinates would be off
    # by whole pixels, and linalg.inv has no half-precision kernels.
    dt, dev = torch.promote_types(depth.dtype, torch.float32), depth.device
    v, u = torch.meshgrid(
        torch.arange(h, dtype=dt, device=dev) + 0.5,
        torch.arange(w, dtype=dt, device=dev) + 0.5,
        indexing="ij",
    )
    pix = torch.stack([u, v, torch.ones_like(u)]).view(1, 3, h * w)
    rays = torch.linalg.inv(target_intrinsics.to(dt)) @ pix  # (B, 3, HW), z = 1
    points = rays * depth.to(dt).view(b, 1, h * w)
    pose = target_to_source.to(dt)
    moved = pose[:, :3, :3] @ points + pose[:, :3, 3:]
    proj = source_intrinsics.to(dt) @ moved
    z = proj[:, 2:]
    in_front = z > min_z
    xy = proj[:, :2] / torch.where(in_front, z, torch.ones_like(z))
    x, y = xy[:, 0], xy[:, 1]
    valid = in_front[:, 0] & (x >= 0) & (x <= ws) & (y >= 0) & (y <= hs)
    grid = torch.stack([2.0 * x / ws - 1.0, 2.0 * y / hs - 1.0], dim=-1).view(b, h, w, 2)
    warped = F.grid_sample(
        source, grid.to(source.dtype), mode="bilinear", padding_mode="border", align_corners=False
    )
    return warped, valid.view(b, 1, h, w)


def min_reprojection(
    errors: torch.Tensor,
    valid: torch.Tensor,
    identity_errors: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum of the reprojection errors over sources, masked and averaged.

    Args:
        errors: (S, B, 1, H, W) photometric error of each warped source against the target.
        valid: (S, B, 1, H, W) bool validity of each warped source (``inverse_warp``).
        identity_errors: (S', B, 1, H, W) errors of unwarped sources (auto-masking): a pixel
            is kept only where the best reprojection error is strictly below all of these.
        mask: (B, 1, H, W) bool, False on pixels that take no part (self-occlusion).

    Returns:
        loss () the mean of the per-pixel minimum over the kept pixels (0 if none), and
        keep (B, 1, H, W) bool: pixels with a valid source, in ``mask``, not auto-masked.
    """
    if errors.dim() != 5 or errors.shape[2] != 1:
        raise ValueError(f"errors must have shape (S, B, 1, H, W), got {tuple(errors.shape)}")
    if valid.shape != errors.shape or valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool tensor of shape {tuple(errors.shape)}")
    inf = torch.full_like(errors, torch.inf)
    best = torch.where(valid, errors, inf).min(0).values
    keep = valid.any(0)
    if identity_errors is not None:
        if identity_errors.dim() != 5 or identity_errors.shape[1:] != errors.shape[1:]:
            raise ValueError(
                f"identity_errors must have shape (S', {', '.join(map(str, errors.shape[1:]))}), "
                f"got {tuple(identity_errors.shape)}"
            )
        keep = keep & (best < identity_errors.min(0).values)
    if mask is not None:
        if mask.shape != keep.shape or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape {tuple(keep.shape)}")
        keep = keep & mask
    total = torch.where(keep, best, torch.zeros_like(best)).sum()
    return total / keep.sum().clamp_min(1), keep


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised inverse depth.

    d = (1 / depth) / mean_ij(1 / depth) per image; the loss is
    mean |dx d| exp(-mean_c |dx I|) + mean |dy d| exp(-mean_c |dy I|) with forward
    differences (``kornia.losses.inverse_depth_smoothness_loss``).

    Args:
        depth: (B, 1, H, W) positive depth.
        image: (B, 3, H, W) image in [0, 1] that sets the edge weights.

    Returns:
        () loss.
    """
    _check_image("depth", depth, 1)
    _check_image("image", image, 3)
    disp = depth.reciprocal()
    disp = disp / disp.mean((2, 3), keepdim=True)
    return inverse_depth_smoothness_loss(disp, image.to(disp.dtype))


def total_loss(
    temporal: torch.Tensor,
    spatial: torch.Tensor,
    spatio_temporal: torch.Tensor,
    smoothness: torch.Tensor,
    weights: LossWeights = LossWeights(),  # noqa: B008 -- frozen, so sharing it is safe
) -> torch.Tensor:
    """temporal + w.spatial spatial + w.spatio_temporal spatio_temporal + w.smoothness smooth."""
    return (
        temporal
        + weights.spatial * spatial
        + weights.spatio_temporal * spatio_temporal
        + weights.smoothness * smoothness
    )


def _family(
    target: torch.Tensor,
    depth: torch.Tensor,
    k: torch.Tensor,
    sources: Sequence[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    mask: torch.Tensor | None,
    automask: bool,
) -> torch.Tensor:
    """Min-reprojection loss of one family; sources are (image, intrinsics, pose) flat over
    (B * N): image (BN, 3, H, W), intrinsics (BN, 3, 3), pose target -> source (BN, 4, 4)."""
    errors, valid, identity = [], [], []
    for image, k_src, pose in sources:
        warped, ok = inverse_warp(image, depth, k, k_src, pose)
        errors.append(photometric_error(warped, target))
        valid.append(ok)
        if automask:
            identity.append(photometric_error(image, target))
    loss, _ = min_reprojection(
        torch.stack(errors), torch.stack(valid), torch.stack(identity) if automask else None, mask
    )
    return loss


def surround_losses(
    images: torch.Tensor,
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    context: Sequence[tuple[torch.Tensor, torch.Tensor]],
    mask: torch.Tensor | None = None,
    weights: LossWeights = LossWeights(),  # noqa: B008 -- frozen, so sharing it is safe
) -> dict[str, torch.Tensor]:
    """All terms for the target frame of a ring rig (camera n neighbours n - 1 and n + 1).

    Args:
        images: (B, N, 3, H, W) target-frame images in [0, 1].
        depth: (B, N, 1, H, W) predicted target-frame depth.
        intrinsics: (B, N, 3, 3) pixel intrinsics (the same at every frame).
        cam_to_ego: (B, N, 4, 4) extrinsics (the same at every frame).
        context: one or more (images (B, N, 3, H, W), ego_motion (B, 4, 4)) of adjacent
            frames, ego_motion the target-ego -> that frame's ego transform.
        mask: (B, N, 1, H, W) bool, False on the ego vehicle's own pixels of the target
            (the sources' own ego pixels are not masked out of the samples).
        weights: weights of the total.

    Returns:
        {"temporal", "spatial", "spatio_temporal", "smoothness", "total"}: () tensors.
    """
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must have shape (B, N, 3, H, W), got {tuple(images.shape)}")
    b, n, _, h, w = images.shape
    if tuple(depth.shape) != (b, n, 1, h, w):
        raise ValueError(f"depth must have shape {(b, n, 1, h, w)}, got {tuple(depth.shape)}")
    if not context:
        raise ValueError("context must hold at least one adjacent frame")
    flat = (b * n,)
    tgt, dep = images.reshape(flat + images.shape[2:]), depth.reshape(flat + depth.shape[2:])
    k = intrinsics.reshape(b * n, 3, 3)
    m = None if mask is None else mask.reshape(b * n, 1, h, w)
    neighbours = [torch.arange(n).roll(s).tolist() for s in (1, -1)]  # n - 1 and n + 1

    def source(
        src_images: torch.Tensor, idx: list[int], motion: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        motion = None if motion is None else motion[:, None].expand(b, n, 4, 4)
        pose = relative_pose(cam_to_ego, cam_to_ego[:, idx], motion)
        return (
            src_images[:, idx].reshape(tgt.shape),
            intrinsics[:, idx].reshape(b * n, 3, 3),
            pose.reshape(b * n, 4, 4),
        )

    same = list(range(n))
    temporal = [source(imgs, same, motion) for imgs, motion in context]
    spatial = [source(images, idx, None) for idx in neighbours]
    spt = [source(imgs, idx, motion) for imgs, motion in context for idx in neighbours]
    terms = {
        "temporal": _family(tgt, dep, k, temporal, m, automask=True),
        "spatial": _family(tgt, dep, k, spatial, m, automask=False),
        "spatio_temporal": _family(tgt, dep, k, spt, m, automask=False),
        "smoothness": smoothness_loss(dep, tgt),
    }
    terms["total"] = total_loss(**terms, weights=weights)
    return terms
