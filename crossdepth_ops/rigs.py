"""Synthetic surround-view rigs: the standard benchmark inputs of docs/spec.md section 5.

A rig is six cameras around a vehicle (yaw 0, +-55, +-110 and 180 degrees; horizontal FOV
about 70 degrees, the back camera about 110; mounted about 1.5 m high and about 1 m from the
rig centre). Each frame places the rig in a random scene made of a ground plane (z = 0),
yawed boxes (cars and buildings at 5-60 m) and an enclosing cylindrical wall of radius
45-60 m, so that every ray hits a surface. One ray per token centre is cast through the
scene: ground and wall vectorised over all tokens of all cameras and frames, each box on
the token rectangle of each camera that can see it (a Python loop over those rectangles,
found on the host from the box corners; no loop over pixels). Because adjacent cameras
really see the same surfaces, the cylinder grid of a rig has the cross-image overlap that
windowed attention is benchmarked on.

Cameras are ordered around the ring, counter-clockwise seen from above: front, front-left,
back-left, back, back-right, front-right, so cameras n and (n + 1) % 6 are neighbours and
overlap.

``make_rig(..., yaw_offset_deg=a)`` turns the whole rig (camera yaws and mounting positions)
by a degrees about the vertical axis. The default rigs put the theta = +-pi seam of the
cylinder grid inside the back camera alone, where the default rule (other images only) finds
no pair across it; a yaw offset of 45 degrees puts the seam inside the overlap of the
back-left and back cameras, so that thousands of candidate pairs cross it at 2x and 4x and
a rig-based test sees the angular wrap.

Ego frame: x forward, y left, z up, ground at z = 0. ``SyntheticRig.points`` are relative to
the rig origin (the centroid of the camera centres, ``geometry.rig_origin``), as docs/spec.md
("Tokens") asks.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .geometry import camera_rays, lift_depth, rig_origin, token_intrinsics

__all__ = ["CONFIGS", "LAYOUTS", "SyntheticRig", "make_rig"]

#: tokens per image (Hp, Wp) of the standard configurations (docs/spec.md section 5).
CONFIGS: dict[str, tuple[int, int]] = {
    "paper": (24, 40),
    "2x": (48, 80),
    "4x": (96, 160),
    "1M": (320, 544),
}


@dataclass(frozen=True)
class _Camera:
    """Mounting and lens of one camera. Angles in degrees, lengths in metres."""

    name: str
    yaw: float  # counter-clockwise from the x (forward) axis
    hfov: float  # horizontal field of view; fx follows from it and the image width
    position: tuple[float, float, float]  # camera centre in the ego frame
    pitch: float  # downward tilt of the optical axis


@dataclass(frozen=True)
class _Layout:
    """A rig: its cameras plus how their pixel intrinsics are derived."""

    cameras: tuple[_Camera, ...]
    # fy / fx: 1 for square pixels; != 1 mimics an image resized to a different aspect.
    pixel_aspect: float
    # Principal point as a fraction of the image (W, H).
    principal_point: tuple[float, float]


_RING = ("front", "front_left", "back_left", "back", "back_right", "front_right")
_YAWS = (0.0, 55.0, 110.0, 180.0, -110.0, -55.0)


def _ddad_cameras() -> tuple[_Camera, ...]:
    # Every camera 1 m out along its own yaw, 1.5 m high, 3 degrees down.
    return tuple(
        _Camera(
            name=name,
            yaw=yaw,
            hfov=110.0 if name == "back" else 70.0,
            position=(math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 1.5),
            pitch=3.0,
        )
        for name, yaw in zip(_RING, _YAWS, strict=True)
    )


def _nuscenes_cameras() -> tuple[_Camera, ...]:
    # A longer, narrower car than DDAD's: centres on an ellipse (1.3 m x 0.9 m), heights
    # 1.50-1.58 m, a narrower front lens, 1 degree of pitch.
    hfov = {"front": 65.0, "back": 110.0}
    height = {"front": 1.50, "front_left": 1.52, "back_left": 1.55, "back": 1.58}
    cams = []
    for name, yaw in zip(_RING, _YAWS, strict=True):
        a = math.radians(yaw)
        mirror = name.replace("right", "left")
        cams.append(
            _Camera(
                name=name,
                yaw=yaw,
                hfov=hfov.get(name, 70.0),
                position=(1.3 * math.cos(a), 0.9 * math.sin(a), height[mirror]),
                pitch=1.0,
            )
        )
    return tuple(cams)


#: the camera rigs ``make_rig`` knows.
LAYOUTS: dict[str, _Layout] = {
    "ddad": _Layout(cameras=_ddad_cameras(), pixel_aspect=1.0, principal_point=(0.5, 0.5)),
    # nuScenes images are 900 x 1600; resizing them to the token grid's aspect (0.6 for every
    # config) stretches rows, so fy = fx * (H / W) / (900 / 1600). Its principal point sits
    # a little right of and below the image centre.
    "nuscenes": _Layout(
        cameras=_nuscenes_cameras(),
        pixel_aspect=0.6 / (900.0 / 1600.0),
        principal_point=(0.51, 0.545),
    ),
}


@dataclass
class SyntheticRig:
    """A batch of B frames of an N-camera rig, with per-token depth and points.

    Attributes:
        points: (B, N, Hp, Wp, 3) float32 token points in the ego frame (x forward, y left,
            z up, metres) relative to the rig origin (centroid of the camera centres).
        depth: (B, N, Hp, Wp) float32 z-depth of each token centre in its camera, in
            (0, max_depth] metres.
        intrinsics: (B, N, 3, 3) float32 pixel intrinsics at full image resolution.
        cam_to_ego: (B, N, 4, 4) float32 camera (OpenCV) to ego transforms.
        image_size: (H, W) = (Hp * patch, Wp * patch) pixels.
        patch: token size in pixels.
        layout: the rig's name in ``LAYOUTS``.
        config: the configuration's name in ``CONFIGS``.
        yaw_offset_deg: how far the whole rig is turned about the vertical axis, degrees.
    """

    points: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    image_size: tuple[int, int]
    patch: int = 16
    layout: str = "ddad"
    config: str = "paper"
    yaw_offset_deg: float = 0.0

    @property
    def n_frames(self) -> int:
        return self.depth.shape[0]

    @property
    def n_cameras(self) -> int:
        return self.depth.shape[1]

    @property
    def n_tokens(self) -> int:
        return self.depth.numel()

    def packed(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Token-major form of docs/spec.md "Tokens", token order (b, n, i, j).

        Returns:
            points (T, 3) float32, image_id (T,) int64 (= n), frame_id (T,) int64 (= b), with
            T = B * N * Hp * Wp, all on the rig's device.
        """
        b, n, hp, wp = self.depth.shape
        dev = self.depth.device
        image_id = torch.arange(n, device=dev).view(1, n, 1, 1).expand(b, n, hp, wp)
        frame_id = torch.arange(b, device=dev).view(b, 1, 1, 1).expand(b, n, hp, wp)
        return self.points.reshape(-1, 3), image_id.reshape(-1), frame_id.reshape(-1)

    def to(self, device: torch.device | str) -> SyntheticRig:
        """A copy with every tensor on ``device``."""
        return dataclasses.replace(
            self,
            points=self.points.to(device),
            depth=self.depth.to(device),
            intrinsics=self.intrinsics.to(device),
            cam_to_ego=self.cam_to_ego.to(device),
        )


def _turned(cam: _Camera, degrees: float) -> _Camera:
    """``cam`` with the rig turned by ``degrees`` counter-clockwise about the vertical axis."""
    a = math.radians(degrees)  # 0 gives back the same floats: cos 0 = 1, sin 0 = 0 exactly
    x, y, z = cam.position
    position = (x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a), z)
    return dataclasses.replace(cam, yaw=cam.yaw + degrees, position=position)


def _cam_to_ego(cam: _Camera) -> torch.Tensor:
    """(4, 4) float64 OpenCV-camera -> ego transform of one camera."""
    yaw, pitch = math.radians(cam.yaw), math.radians(cam.pitch)
    forward = (math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), -math.sin(pitch))
    right = (math.sin(yaw), -math.cos(yaw), 0.0)
    # OpenCV is right-handed with y = z x x ("down" = forward x right).
    down = (
        forward[1] * right[2] - forward[2] * right[1],
        forward[2] * right[0] - forward[0] * right[2],
        forward[0] * right[1] - forward[1] * right[0],
    )
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 0] = torch.tensor(right, dtype=torch.float64)
    m[:3, 1] = torch.tensor(down, dtype=torch.float64)
    m[:3, 2] = torch.tensor(forward, dtype=torch.float64)
    m[:3, 3] = torch.tensor(cam.position, dtype=torch.float64)
    return m


def _intrinsics(cam: _Camera, layout: _Layout, height: int, width: int) -> torch.Tensor:
    """(3, 3) float64 pixel intrinsics of one camera for an image of height x width."""
    fx = 0.5 * width / math.tan(math.radians(cam.hfov) / 2.0)
    return torch.tensor(
        [
            [fx, 0.0, layout.principal_point[0] * width],
            [0.0, fx * layout.pixel_aspect, layout.principal_point[1] * height],
            [0.0, 0.0, 1.0],
        ],
        dtype=torch.float64,
    )


# Scene content per frame. Fixed counts keep every frame's box tensor the same shape.
_N_CARS = 16
_N_BUILDINGS = 10


def _uniform(g: torch.Generator, n: int, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def _sample_scene(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random scene of one frame.

    Returns:
        wall (3,) float64 (centre x, centre y, radius) of the enclosing cylinder, and boxes
        (M, 6) float64 rows (centre x, centre y, yaw, half length, half width, height); every
        box stands on the ground, lies inside the wall and keeps >= 3 m from the rig centre.
    """
    g = torch.Generator().manual_seed(seed)
    wall_xy = _uniform(g, 2, -3.0, 3.0)
    wall_r = _uniform(g, 1, 45.0, 60.0)
    # Cars: 4-5 m x 1.8-2 m x 1.4-1.8 m, roughly aligned with the road (yaw near 0 or 90).
    car_half = torch.stack([_uniform(g, _N_CARS, 2.0, 2.5), _uniform(g, _N_CARS, 0.9, 1.0)], dim=-1)
    car_h = _uniform(g, _N_CARS, 1.4, 1.8)
    road = torch.randint(0, 2, (_N_CARS,), generator=g).double() * (math.pi / 2)
    car_yaw = road + _uniform(g, _N_CARS, -0.3, 0.3)
    # Buildings: 8-24 m footprints, 6-25 m tall, any yaw.
    bld_half = _uniform(g, 2 * _N_BUILDINGS, 4.0, 12.0).view(_N_BUILDINGS, 2)
    bld_h = _uniform(g, _N_BUILDINGS, 6.0, 25.0)
    bld_yaw = _uniform(g, _N_BUILDINGS, -math.pi, math.pi)

    half = torch.cat([car_half, bld_half])
    reach = torch.linalg.vector_norm(half, dim=-1)  # bounding radius of the footprint
    # Cars on the near ring (5-30 m), buildings further out, all clear of rig and wall.
    near = torch.cat([torch.full((_N_CARS,), 5.0), torch.full((_N_BUILDINGS,), 15.0)])
    far = torch.cat([torch.full((_N_CARS,), 30.0), torch.full((_N_BUILDINGS,), 60.0)])
    lo = torch.maximum(near, reach + 3.0)
    hi = torch.minimum(far, wall_r - reach - wall_xy.norm()).clamp_min(lo)
    m = _N_CARS + _N_BUILDINGS
    rho = lo + (hi - lo) * torch.rand(m, generator=g, dtype=torch.float64)
    phi = _uniform(g, m, -math.pi, math.pi)
    boxes = torch.stack(
        [
            rho * torch.cos(phi),
            rho * torch.sin(phi),
            torch.cat([car_yaw, bld_yaw]),
            half[:, 0],
            half[:, 1],
            torch.cat([car_h, bld_h]),
        ],
        dim=-1,
    )
    return torch.cat([wall_xy, wall_r]), boxes


def _scene_in_ego(
    wall: torch.Tensor, boxes: torch.Tensor, pose: tuple[float, float, float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """A scene (as ``_sample_scene`` returns it) seen from the ego at a planar pose.

    Args:
        wall: (3,) float64 cylinder (centre x, centre y, radius) in the scene frame.
        boxes: (M, 6) float64 boxes in the scene frame.
        pose: (x, y, yaw in degrees) of the ego in the scene frame.

    Returns:
        wall (3,) and boxes (M, 6) in that ego's frame: the ground stays at z = 0, centres
        move by the inverse pose and box yaws turn by -yaw.
    """
    x, y, yaw = pose
    a = math.radians(yaw)
    cos, sin = math.cos(a), math.sin(a)

    def to_ego(px: torch.Tensor, py: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dx, dy = px - x, py - y
        return cos * dx + sin * dy, -sin * dx + cos * dy

    wx, wy = to_ego(wall[0:1], wall[1:2])
    bx, by = to_ego(boxes[:, 0], boxes[:, 1])
    moved = torch.stack([bx, by, boxes[:, 2] - a, boxes[:, 3], boxes[:, 4], boxes[:, 5]], -1)
    return torch.cat([wx, wy, wall[2:]]), moved


def _cameras_free(wall: torch.Tensor, boxes: torch.Tensor, centres: torch.Tensor) -> bool:
    """True if every camera centre (N, 3) lies inside the wall (3,) and outside the boxes."""
    r = torch.linalg.vector_norm(centres[:, :2] - wall[None, :2], dim=-1)
    lx = centres[:, None, 0] - boxes[None, :, 0]
    ly = centres[:, None, 1] - boxes[None, :, 1]
    cos, sin = torch.cos(boxes[:, 2]), torch.sin(boxes[:, 2])
    inside = (
        ((cos * lx + sin * ly).abs() <= boxes[:, 3])
        & ((-sin * lx + cos * ly).abs() <= boxes[:, 4])
        & (centres[:, None, 2] <= boxes[:, 5])
    )
    return bool((r < wall[2]).all()) and not bool(inside.any())


def _slab(lo: float, hi: float, inv_d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit ray lengths of the slab lo <= t * d <= hi (lo, hi relative to origin)."""
    t1, t2 = lo * inv_d, hi * inv_d
    return torch.minimum(t1, t2), torch.maximum(t1, t2)


def _box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 6) boxes as in ``_sample_scene`` -> (..., 8, 3) corners in the ego frame."""
    sx = boxes.new_tensor([-1.0, 1.0, 1.0, -1.0] * 2)
    sy = boxes.new_tensor([-1.0, -1.0, 1.0, 1.0] * 2)
    sz = boxes.new_tensor([0.0] * 4 + [1.0] * 4)
    cx, cy, yaw, hx, hy, hz = (boxes[..., k, None] for k in range(6))
    lx, ly = sx * hx, sy * hy
    x = cx + torch.cos(yaw) * lx - torch.sin(yaw) * ly
    y = cy + torch.sin(yaw) * lx + torch.cos(yaw) * ly
    return torch.stack([x, y, (sz * hz).expand_as(x)], dim=-1)


# Corner pairs (indices into _box_corners' 8 corners) forming the 12 edges of a box.
_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)
)  # fmt: skip
# Hits closer than this to a camera's image plane cannot happen (boxes keep >= 1 m away).
_NEAR_PLANE = 1e-3


def _box_footprints(
    boxes: torch.Tensor, cam_to_ego: torch.Tensor, token_k: torch.Tensor, hp: int, wp: int
) -> list[tuple[int, int, int, int, int, int, int]]:
    """Token rectangles that can see each box: the culling that keeps ray casting cheap.

    The part of a (convex) box in front of a camera's near plane is the convex hull of its
    corners in front and of the points where its edges cross the plane, so the tokens whose
    rays can hit it lie in the bounding rectangle of those points' projections.

    Args:
        boxes: (B, M, 6) float64 per-frame boxes.
        cam_to_ego: (N, 4, 4) float64 extrinsics.
        token_k: (N, 3, 3) float64 token-grid intrinsics.
        hp, wp: token grid size.

    Returns:
        (b, m, n, i0, i1, j0, j1) for every box m of frame b that may cover tokens
        [i0, i1) x [j0, j1) of camera n.
    """
    ego_to_cam = torch.linalg.inv(cam_to_ego)
    corners = _box_corners(boxes)  # (B, M, 8, 3)
    cam = torch.einsum("nij,bmkj->bmnki", ego_to_cam[:, :3, :3], corners)
    cam = cam + ego_to_cam[None, None, :, None, :3, 3]  # (B, M, N, 8, 3)
    edges = torch.tensor(_EDGES)
    a, b = cam[..., edges[:, 0], :], cam[..., edges[:, 1], :]  # (B, M, N, 12, 3)
    za, zb = a[..., 2:], b[..., 2:]
    crosses = (za - _NEAR_PLANE) * (zb - _NEAR_PLANE) < 0
    w = ((_NEAR_PLANE - za) / torch.where(crosses, zb - za, 1.0)).clamp(0.0, 1.0)
    cut = torch.where(crosses, a + w * (b - a), a)  # crossing point, else a corner
    pts = torch.cat([cam, cut], dim=-2)  # (B, M, N, 20, 3)
    front = pts[..., 2] >= _NEAR_PLANE * (1 - 1e-9)
    tok = torch.einsum("nij,bmnkj->bmnki", token_k, pts)
    z = pts[..., 2].clamp_min(_NEAR_PLANE * (1 - 1e-9))

    def extent(coord: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        # Points behind the near plane take no part in the bound.
        lo = torch.where(front, coord, torch.inf).amin(-1)
        hi = torch.where(front, coord, -torch.inf).amax(-1)
        lo = torch.floor(lo.clamp(-1.0, size + 1.0)).clamp(0, size)
        hi = (torch.floor(hi.clamp(-1.0, size + 1.0)) + 1).clamp(0, size)
        return lo.long(), hi.long()

    j0, j1 = extent(tok[..., 0] / z, wp)
    i0, i1 = extent(tok[..., 1] / z, hp)
    keep = front.any(-1) & (i1 > i0) & (j1 > j0)
    rects = torch.stack([i0, i1, j0, j1], dim=-1)[keep].tolist()
    return [(b, m, n, *r) for (b, m, n), r in zip(keep.nonzero().tolist(), rects, strict=True)]


def _ray_cast(
    origins: list[list[float]],
    dirs: torch.Tensor,
    wall: torch.Tensor,
    boxes: list[list[float]] | list[tuple[float, ...]],
    footprints: list[tuple[int, int, int, int, int, int, int]],
) -> torch.Tensor:
    """Distance to the first surface along each ray.

    Args:
        origins: origins[n] = centre (x, y, z) of camera n (ego frame).
        dirs: (N, Hp, Wp, 3) unit ray directions (ego frame).
        wall: (B, 3) per-frame cylinder (centre x, centre y, radius); every origin inside.
        boxes: boxes[b][m] = (centre x, centre y, yaw, half length, half width, height) as in
            ``_sample_scene``; no origin inside a box.
        footprints: the token rectangles to test each box on (``_box_footprints``).

    Returns:
        (B, N, Hp, Wp) ray length to the nearest of ground, boxes and wall (positive; huge
        only for rays parallel to the wall's axis).
    """
    centres = torch.tensor(origins, dtype=dirs.dtype, device=dirs.device)
    ox, oy, oz = (centres[None, :, None, None, k] for k in range(3))  # (1, N, 1, 1)
    dx, dy, dz = (dirs[None, ..., k] for k in range(3))  # (1, N, Hp, Wp)

    # Wall: positive root of |p + t d|_xy = r with p inside, written as -2c / (b + sqrt(disc))
    # (no cancellation, finite for vertical rays up to the clamp).
    wx, wy, wr = (wall[:, k, None, None, None] for k in range(3))  # (B, 1, 1, 1)
    px, py = ox - wx, oy - wy
    a = dx * dx + dy * dy
    b = 2.0 * (px * dx + py * dy)
    c = px * px + py * py - wr * wr
    t = -2.0 * c / (b + torch.sqrt(b * b - 4.0 * a * c)).clamp_min(1e-12)

    ground = -oz / dz.clamp_max(-1e-12)
    t = torch.where(dz < 0, torch.minimum(t, ground), t)

    # 1 / 0 = inf gives the right slab bounds for axis-parallel rays; the only NaN, from a
    # ray inside a face plane (0 * inf), fails every comparison below and counts as a miss.
    inv_dz = dirs[..., 2].reciprocal()
    for f, m, n, i0, i1, j0, j1 in footprints:
        bx, by, yaw, hx, hy, hz = boxes[f][m]
        cx, cy, cz = origins[n]
        cos, sin = math.cos(yaw), math.sin(yaw)
        d = dirs[n, i0:i1, j0:j1]
        # Ray in the box's own frame, where it is an axis-aligned slab intersection.
        lx = cos * (cx - bx) + sin * (cy - by)
        ly = -sin * (cx - bx) + cos * (cy - by)
        inv_x = (cos * d[..., 0] + sin * d[..., 1]).reciprocal()
        inv_y = (cos * d[..., 1] - sin * d[..., 0]).reciprocal()
        near, far = _slab(-hx - lx, hx - lx, inv_x)
        near_y, far_y = _slab(-hy - ly, hy - ly, inv_y)
        near_z, far_z = _slab(-cz, hz - cz, inv_dz[n, i0:i1, j0:j1])
        near = torch.maximum(torch.maximum(near, near_y), near_z)
        far = torch.minimum(torch.minimum(far, far_y), far_z)
        current = t[f, n, i0:i1, j0:j1]
        hit = (near <= far) & (near > 0) & (near < current)
        t[f, n, i0:i1, j0:j1] = torch.where(hit, near, current)
    return t


def make_rig(
    config: str = "paper",
    n_frames: int = 1,
    layout: str = "ddad",
    seed: int = 0,
    device: torch.device | str | None = None,
    *,
    patch: int = 16,
    max_depth: float = 80.0,
    yaw_offset_deg: float = 0.0,
    ego_poses: Sequence[tuple[float, float, float]] | None = None,
) -> SyntheticRig:
    """Ray-cast a batch of synthetic surround-view frames.

    Frame b's scene depends only on (seed, b): the first frames of a longer batch equal a
    shorter batch with the same seed. The same arguments give the same rig on a device.

    Args:
        config: a key of ``CONFIGS``, fixing the token grid (Hp, Wp) of every image.
        n_frames: number of frames B (each its own scene, same rig).
        layout: a key of ``LAYOUTS`` ("ddad" or "nuscenes").
        seed: non-negative int seeding the scenes.
        device: where the rig is computed and returned (default: CPU).
        patch: token size in pixels; image_size = (Hp * patch, Wp * patch).
        max_depth: cap on the z-depth, metres (rays that would run further report it).
        yaw_offset_deg: turn the whole rig (camera yaws and mounting positions) by this many
            degrees counter-clockwise about the vertical axis; the scenes stay where they
            are. 45 puts the theta = +-pi seam of the cylinder grid inside the overlap of the
            back-left and back cameras (0, the default, keeps it inside the back camera).
        ego_poses: one planar pose (x, y, yaw in degrees) of the ego in the scene frame per
            frame: every frame then sees the one scene of frame 0 from its own pose, a
            vehicle moving through a static scene (every camera must stay inside the wall
            and outside the boxes). None (the default): each frame is its own scene, seen
            from the scene origin.

    Returns:
        A ``SyntheticRig`` with B = n_frames, N = 6 cameras, float32 tensors on ``device``.
    """
    if config not in CONFIGS:
        raise ValueError(f"config must be one of {sorted(CONFIGS)}, got {config!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    for name, value in (("n_frames", n_frames), ("patch", patch)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth!r}")
    is_number = isinstance(yaw_offset_deg, (int, float)) and not isinstance(yaw_offset_deg, bool)
    if not (is_number and math.isfinite(yaw_offset_deg)):
        raise ValueError(f"yaw_offset_deg must be a finite number, got {yaw_offset_deg!r}")
    if ego_poses is not None:
        try:
            poses = [tuple(p) for p in ego_poses]
        except TypeError:
            poses = []
        if len(poses) != n_frames or not all(
            len(p) == 3 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in p)
            for p in poses
        ):
            raise ValueError(
                f"ego_poses must hold n_frames = {n_frames} finite (x, y, yaw_deg) triples, "
                f"got {ego_poses!r}"
            )
    device = torch.device("cpu") if device is None else torch.device(device)

    hp, wp = CONFIGS[config]
    height, width = hp * patch, wp * patch
    rig = LAYOUTS[layout]
    cameras = [_turned(c, float(yaw_offset_deg)) for c in rig.cameras]
    cam_to_ego64 = torch.stack([_cam_to_ego(c) for c in cameras])
    intrinsics64 = torch.stack([_intrinsics(c, rig, height, width) for c in cameras])
    cam_to_ego = cam_to_ego64.float().to(device)
    intrinsics = intrinsics64.float().to(device)

    # Per-frame seeds (seed, b) -> one integer, so frame b never depends on n_frames.
    if ego_poses is None:
        scenes = [_sample_scene(seed * (1 << 20) + b) for b in range(n_frames)]
    else:
        scene = _sample_scene(seed * (1 << 20))
        scenes = [_scene_in_ego(*scene, p) for p in poses]
        for b, (w, bx) in enumerate(scenes):
            if not _cameras_free(w, bx, cam_to_ego64[:, :3, 3]):
                raise ValueError(
                    f"ego_poses[{b}] = {poses[b]} puts a camera outside the wall or inside a box"
                )
    wall = torch.stack([w for w, _ in scenes]).float().to(device)
    boxes = torch.stack([bx for _, bx in scenes])  # (B, M, 6) float64, host
    # Culling runs on the host copies, so nothing is read back from the device.
    footprints = _box_footprints(boxes, cam_to_ego64, token_intrinsics(intrinsics64, patch), hp, wp)

    rays_cam = camera_rays(intrinsics, hp, wp, patch)  # (N, Hp, Wp, 3)
    rays_ego = torch.einsum("nij,nhwj->nhwi", cam_to_ego[:, :3, :3], rays_cam)
    t = _ray_cast(cam_to_ego64[:, :3, 3].tolist(), rays_ego, wall, boxes.tolist(), footprints)
    depth = (t * rays_cam[None, ..., 2]).clamp_max(max_depth).contiguous()

    n = len(cameras)
    intrinsics = intrinsics.expand(n_frames, n, 3, 3).contiguous()
    cam_to_ego = cam_to_ego.expand(n_frames, n, 4, 4).contiguous()
    points = lift_depth(depth, intrinsics, cam_to_ego, patch, origin=rig_origin(cam_to_ego))
    return SyntheticRig(
        points=points.contiguous(),
        depth=depth,
        intrinsics=intrinsics,
        cam_to_ego=cam_to_ego,
        image_size=(height, width),
        patch=patch,
        layout=layout,
        config=config,
        yaw_offset_deg=float(yaw_offset_deg),
    )
