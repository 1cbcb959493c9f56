"""Camera geometry helpers: from per-token depth to the rig-frame points the grid bins.

Conventions (docs/spec.md "Tokens"):

- camera frame: OpenCV, x right, y down, z forward; depth is the z coordinate (z-depth);
- ego (rig) frame: x forward, y left, z up, metres;
- ``cam_to_ego`` (..., 4, 4) maps homogeneous camera coordinates to ego coordinates, so its
  rotation block already contains the OpenCV -> ego axis change;
- ``intrinsics`` (..., 3, 3) are pixel intrinsics of the full-resolution image
  ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; a ViT with patch size ``p`` puts the centre of
  token (i, j) at pixel ((j + 0.5) * p, (i + 0.5) * p).

Everything is pure torch, batched over leading dimensions, differentiable, and works for any
floating dtype on any device.
"""

from __future__ import annotations

import torch

__all__ = ["rig_origin", "token_intrinsics", "camera_rays", "lift_depth"]


def _check_float(name: str, t: torch.Tensor) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must have a floating dtype, got {t.dtype}")


def _check_matrix(name: str, t: torch.Tensor, n: int) -> None:
    _check_float(name, t)
    if t.dim() < 2 or tuple(t.shape[-2:]) != (n, n):
        raise ValueError(f"{name} must have shape (..., {n}, {n}), got {tuple(t.shape)}")


def _check_positive_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value <= 0:
        raise ValueError(f"{name} must be positive, got {value}")


def rig_origin(cam_to_ego: torch.Tensor) -> torch.Tensor:
    """Centroid of the camera projection centres, the origin of the cylinder.

    Args:
        cam_to_ego: (..., N, 4, 4) floating camera-to-ego extrinsics of the N cameras of a rig.

    Returns:
        (..., 3) tensor of cam_to_ego's dtype: the mean over the N cameras of the translation
        column (the camera centre in the ego frame).
    """
    _check_matrix("cam_to_ego", cam_to_ego, 4)
    if cam_to_ego.dim() < 3 or cam_to_ego.shape[-3] == 0:
        raise ValueError(
            f"cam_to_ego must have shape (..., N, 4, 4) with N >= 1, got {tuple(cam_to_ego.shape)}"
        )
    return cam_to_ego[..., :3, 3].mean(dim=-2)


def token_intrinsics(intrinsics: torch.Tensor, patch: int) -> torch.Tensor:
    """Pixel intrinsics -> intrinsics of the token grid.

    Token (i, j) has its centre at pixel ((j + 0.5) * patch, (i + 0.5) * patch), so in token
    units fx' = fx / patch, fy' = fy / patch, s' = s / patch, cx' = cx / patch - 0.5,
    cy' = cy / patch - 0.5.

    Args:
        intrinsics: (..., 3, 3) floating pixel intrinsics.
        patch: token size in pixels (positive int).

    Returns:
        (..., 3, 3) tensor of intrinsics' dtype; projecting a camera point with it gives
        continuous token coordinates (column j, row i).
    """
    _check_matrix("intrinsics", intrinsics, 3)
    _check_positive_int("patch", patch)
    scale = intrinsics.new_tensor([1.0 / patch, 1.0 / patch, 1.0]).unsqueeze(-1)
    # Only the first two rows change: K' = S K - 0.5 * e_{0,1} (x) e_2, S = diag(1/p, 1/p, 1).
    shift = intrinsics.new_zeros(3, 3)
    shift[0, 2] = 0.5
    shift[1, 2] = 0.5
    return intrinsics * scale - shift


def _normalised_coords(intrinsics: torch.Tensor, hp: int, wp: int, patch: int) -> torch.Tensor:
    """(..., Hp, Wp, 3) camera-frame directions with z = 1 through the token centres."""
    k = token_intrinsics(intrinsics, patch)
    fx = k[..., 0, 0, None, None]
    skew = k[..., 0, 1, None, None]
    cx = k[..., 0, 2, None, None]
    fy = k[..., 1, 1, None, None]
    cy = k[..., 1, 2, None, None]
    rows = torch.arange(hp, dtype=k.dtype, device=k.device)[:, None]
    cols = torch.arange(wp, dtype=k.dtype, device=k.device)[None, :]
    # Inverse of the upper-triangular K: y first, then x with the skew term removed.
    y = (rows - cy) / fy
    x = (cols - cx - skew * y) / fx
    x, y = torch.broadcast_tensors(x, y)
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def camera_rays(intrinsics: torch.Tensor, Hp: int, Wp: int, patch: int) -> torch.Tensor:
    """Unit viewing rays through the token centres, in the camera (OpenCV) frame.

    Args:
        intrinsics: (..., 3, 3) floating pixel intrinsics.
        Hp, Wp: token grid size (rows, columns), positive ints.
        patch: token size in pixels.

    Returns:
        (..., Hp, Wp, 3) unit vectors of intrinsics' dtype; the ray of token (i, j) passes
        through pixel ((j + 0.5) * patch, (i + 0.5) * patch) and has a positive z component.
    """
    _check_matrix("intrinsics", intrinsics, 3)
    _check_positive_int("Hp", Hp)
    _check_positive_int("Wp", Wp)
    _check_positive_int("patch", patch)
    d = _normalised_coords(intrinsics, Hp, Wp, patch)
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


def lift_depth(
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    patch: int,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Lift per-token z-depth to points in the rig frame, relative to the rig origin.

    For token (i, j) of camera n of frame b with depth d:
        X_cam = d * K'^-1 [j, i, 1]^T           (K' = token_intrinsics(K, patch))
        X_ego = R X_cam + t                      ([R | t] = cam_to_ego[b, n, :3])
        out   = X_ego - origin[b]

    Args:
        depth: (B, N, Hp, Wp) floating z-depth in metres (any value; NaN/Inf propagate).
        intrinsics: (B, N, 3, 3) floating pixel intrinsics.
        cam_to_ego: (B, N, 4, 4) floating camera-to-ego extrinsics.
        patch: token size in pixels (positive int).
        origin: (B, 3) or (3,) floating rig origin in the ego frame; None computes it with
            ``rig_origin(cam_to_ego)`` (the centroid of the camera centres, per frame).

    Returns:
        (B, N, Hp, Wp, 3) points, x forward, y left, z up, in the promoted dtype of the inputs;
        differentiable with respect to every floating input.
    """
    _check_float("depth", depth)
    if depth.dim() != 4:
        raise ValueError(f"depth must have shape (B, N, Hp, Wp), got {tuple(depth.shape)}")
    b, n, hp, wp = depth.shape
    _check_matrix("intrinsics", intrinsics, 3)
    if tuple(intrinsics.shape) != (b, n, 3, 3):
        raise ValueError(
            f"intrinsics must have shape (B, N, 3, 3) = {(b, n, 3, 3)} to match depth, "
            f"got {tuple(intrinsics.shape)}"
        )
    _check_matrix("cam_to_ego", cam_to_ego, 4)
    if tuple(cam_to_ego.shape) != (b, n, 4, 4):
        raise ValueError(
            f"cam_to_ego must have shape (B, N, 4, 4) = {(b, n, 4, 4)} to match depth, "
            f"got {tuple(cam_to_ego.shape)}"
        )
    _check_positive_int("patch", patch)
    if origin is None:
        origin = rig_origin(cam_to_ego)
    else:
        _check_float("origin", origin)
        if tuple(origin.shape) not in ((b, 3), (3,)):
            raise ValueError(
                f"origin must have shape (B, 3) = {(b, 3)} or (3,), got {tuple(origin.shape)}"
            )
        origin = origin.expand(b, 3)
    for name, t in (("intrinsics", intrinsics), ("cam_to_ego", cam_to_ego), ("origin", origin)):
        if t.device != depth.device:
            raise ValueError(f"{name} must be on depth's device {depth.device}, got {t.device}")

    dtype = torch.promote_types(
        torch.promote_types(depth.dtype, intrinsics.dtype),
        torch.promote_types(cam_to_ego.dtype, origin.dtype),
    )
    coords = _normalised_coords(intrinsics.to(dtype), hp, wp, patch)  # (B, N, Hp, Wp, 3)
    x_cam = coords * depth.to(dtype).unsqueeze(-1)
    rot = cam_to_ego[..., :3, :3].to(dtype)  # (B, N, 3, 3)
    trans = cam_to_ego[..., :3, 3].to(dtype)  # (B, N, 3)
    x_ego = torch.einsum("bnij,bnhwj->bnhwi", rot, x_cam) + trans[:, :, None, None, :]
    return x_ego - origin.to(dtype)[:, None, None, None, :]
