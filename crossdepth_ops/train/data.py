"""Synthetic surround-view sequences: a textured static scene seen by the rig of a moving ego.

``make_sequence`` ray-casts one ``crossdepth_ops.rigs`` scene per pixel (``make_rig`` with
``patch=1``, so a token is a pixel) from the ego poses of a vehicle driving along an arc, and
colours each pixel by a procedural texture of its world hit point. The same surface has the
same colour in every camera and at every frame, so warping one view into another with the
ground-truth depth and pose reproduces it wherever the surface is visible in both: the
photometric losses of ``crossdepth_ops.train.losses`` are meaningful on these data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from crossdepth_ops.geometry import rig_origin
from crossdepth_ops.rigs import CONFIGS, make_rig

__all__ = ["SyntheticSequence", "make_sequence", "texture"]

# The texture is a sum of sinusoids of the point p scaled by 1 / (1 + |p| / _R0), |p| its
# distance from the scene origin, near which the ego drives. The scaling stretches the
# pattern in proportion to the distance beyond _R0, as a pixel's footprint grows, so one
# period spans a similar number of pixels near and far: fine enough that a wrong depth
# shows, coarse enough that bilinear resampling stays accurate. With wave numbers of 8-20
# rad/m a period covers roughly 5-15 pixels of a "2x" (48 x 80) image.
_K_MIN, _K_MAX = 8.0, 20.0
_R0 = 3.0  # metres
_WAVES = 4  # sinusoids per colour channel


@dataclass
class SyntheticSequence:
    """B consecutive frames of an N-camera rig in one static scene.

    Attributes:
        images: (B, N, 3, H, W) float32 RGB in [0, 1].
        depth: (B, N, 1, H, W) float32 ground-truth z-depth, metres.
        intrinsics: (B, N, 3, 3) float32 pixel intrinsics of the (H, W) images.
        cam_to_ego: (B, N, 4, 4) float32 camera (OpenCV) -> ego extrinsics.
        ego_to_world: (B, 4, 4) float32 ego pose of each frame in the scene (world) frame.
    """

    images: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    ego_to_world: torch.Tensor

    def ego_motion(self, target: int, source: int) -> torch.Tensor:
        """(4, 4) target-frame ego -> source-frame ego transform."""
        return torch.linalg.inv(self.ego_to_world[source]) @ self.ego_to_world[target]

    def context(
        self, target: int, sources: Sequence[int]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The ``context`` of ``losses.surround_losses`` for frame ``target``.

        Returns:
            one (images (1, N, 3, H, W), ego_motion (1, 4, 4)) per source frame, the ground-
            truth target-ego -> source-ego motion.
        """
        return [(self.images[s][None], self.ego_motion(target, s)[None]) for s in sources]


def texture(points: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Procedural colour of world points: per channel a mean of sinusoids of the position.

    colour_c = 1/2 + 1/2 mean_w sin(k_cw . p / (1 + |p| / 3 m) + phase_cw).

    Args:
        points: (..., 3) world points, metres.
        seed: picks the wave vectors and phases.

    Returns:
        (..., 3) colours in [0, 1], a smooth function of the point only.
    """
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(3, _WAVES, 3, generator=g, dtype=torch.float64)
    dirs = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
    k = _K_MIN + (_K_MAX - _K_MIN) * torch.rand(3, _WAVES, 1, generator=g, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(3, _WAVES, generator=g, dtype=torch.float64)
    waves = (dirs * k).to(points)
    scaled = points / (1.0 + torch.linalg.vector_norm(points, dim=-1, keepdim=True) / _R0)
    arg = torch.einsum("...d,cwd->...cw", scaled, waves) + phase.to(points)
    return 0.5 + 0.5 * torch.sin(arg).mean(-1)


def _planar_pose(x: float, y: float, yaw_deg: float) -> torch.Tensor:
    a = math.radians(yaw_deg)
    m = torch.eye(4, dtype=torch.float64)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
    m[0, 3], m[1, 3] = x, y
    return m


def make_sequence(
    n_frames: int = 3,
    config: str = "2x",
    layout: str = "ddad",
    seed: int = 0,
    *,
    speed: float = 1.0,
    yaw_rate_deg: float = 2.0,
) -> SyntheticSequence:
    """Render a sequence of a vehicle driving along an arc through one synthetic scene.

    The ego moves ``speed`` metres and turns ``yaw_rate_deg`` degrees per frame, centred on
    the scene origin: frame b sits at arc length speed * (b - (B - 1) / 2).

    Args:
        n_frames: number of frames B (positive int).
        config: a key of ``crossdepth_ops.rigs.CONFIGS``; the image size (H, W) is its token
            grid (one ray per pixel), e.g. "2x" -> 48 x 80.
        layout: a key of ``crossdepth_ops.rigs.LAYOUTS``.
        seed: the scene and the texture.
        speed: metres per frame (|speed| * B should stay below about 6 m, so that the
            cameras keep clear of the scene's boxes; ``make_rig`` raises ValueError for a
            camera inside a box).
        yaw_rate_deg: heading change per frame, degrees.

    Returns:
        A ``SyntheticSequence`` on the CPU.
    """
    if config not in CONFIGS:
        raise ValueError(f"config must be one of {sorted(CONFIGS)}, got {config!r}")
    for name, value in (("speed", speed), ("yaw_rate_deg", yaw_rate_deg)):
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames <= 0:
        raise ValueError(f"n_frames must be a positive int, got {n_frames!r}")
    w = math.radians(yaw_rate_deg)
    poses = []
    for b in range(n_frames):
        s = b - (n_frames - 1) / 2.0
        # Exact arc of constant speed and yaw rate (a straight line for w = 0).
        if w == 0.0:
            x, y = speed * s, 0.0
        else:
            x, y = speed / w * math.sin(w * s), speed / w * (1.0 - math.cos(w * s))
        poses.append((x, y, yaw_rate_deg * s))
    rig = make_rig(config, n_frames, layout, seed, patch=1, ego_poses=poses)
    ego_to_world = torch.stack([_planar_pose(*p) for p in poses]).float()
    # Rig points are ego-frame, relative to the rig origin: back to the ego, then the world.
    ego = rig.points + rig_origin(rig.cam_to_ego)[:, None, None, None, :]
    rot, trans = ego_to_world[:, None, None, None, :3, :3], ego_to_world[:, None, None, None, :3, 3]
    world = (rot @ ego.unsqueeze(-1)).squeeze(-1) + trans
    images = texture(world.double(), seed).float().permute(0, 1, 4, 2, 3).contiguous()
    return SyntheticSequence(
        images=images,
        depth=rig.depth.unsqueeze(2).contiguous(),
        intrinsics=rig.intrinsics,
        cam_to_ego=rig.cam_to_ego,
        ego_to_world=ego_to_world,
    )
