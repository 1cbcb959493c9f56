"""crossdepth_ops.geometry: hand-worked poses, projections and argument checks."""

from __future__ import annotations

import math

import pytest
import torch

from crossdepth_ops.geometry import camera_rays, lift_depth, rig_origin, token_intrinsics

DTYPES = [torch.float32, torch.float64]

# A camera looking along ego +y (yaw 90 degrees, no pitch), centre at (0, 1, 1.5): its right
# (OpenCV x) is ego +x, its down (y) is ego -z, its forward (z) is ego +y.
LEFT_CAM = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 1.0],
    [0.0, -1.0, 0.0, 1.5],
    [0.0, 0.0, 0.0, 1.0],
]
# A camera looking along ego +x (yaw 0), centre at (2, 0, 1.5).
FRONT_CAM = [
    [0.0, 0.0, 1.0, 2.0],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 1.5],
    [0.0, 0.0, 0.0, 1.0],
]
# Pixel intrinsics whose principal point is the centre of token (1, 2) for patch 16:
# cx = (2 + 0.5) * 16 = 40, cy = (1 + 0.5) * 16 = 24.
K = [[32.0, 0.0, 40.0], [0.0, 16.0, 24.0], [0.0, 0.0, 1.0]]
PATCH = 16


def _rig(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, 2, 3, 3) intrinsics and (1, 2, 4, 4) extrinsics of the two cameras above."""
    k = torch.tensor([K, K], dtype=dtype)[None]
    c2e = torch.tensor([LEFT_CAM, FRONT_CAM], dtype=dtype)[None]
    return k, c2e


@pytest.mark.parametrize("dtype", DTYPES)
def test_rig_origin_is_centroid_of_centres(dtype: torch.dtype) -> None:
    _, c2e = _rig(dtype)
    origin = rig_origin(c2e)
    assert origin.shape == (1, 3) and origin.dtype == dtype
    torch.testing.assert_close(origin, torch.tensor([[1.0, 0.5, 1.5]], dtype=dtype))
    # Extra leading dimensions broadcast; a rotation does not move the centre.
    c2e2 = c2e.expand(4, 3, 2, 4, 4).clone()
    c2e2[1, 2, 0, :3, :3] = torch.eye(3, dtype=dtype)
    c2e2[1, 2, 0, 0, 3] = 4.0
    origin2 = rig_origin(c2e2)
    assert origin2.shape == (4, 3, 3)
    torch.testing.assert_close(origin2[1, 2], torch.tensor([3.0, 0.5, 1.5], dtype=dtype))
    torch.testing.assert_close(origin2[0, 0], origin[0])


def test_token_intrinsics_hand_worked() -> None:
    k = torch.tensor([[500.0, 2.0, 320.0], [0.0, 400.0, 192.0], [0.0, 0.0, 1.0]])
    expected = torch.tensor([[31.25, 0.125, 19.5], [0.0, 25.0, 11.5], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(token_intrinsics(k, 16), expected)
    # Batched input keeps its shape.
    assert token_intrinsics(k.expand(2, 5, 3, 3), 8).shape == (2, 5, 3, 3)


def test_token_intrinsics_maps_pixel_centres_to_token_indices() -> None:
    k = torch.tensor(K, dtype=torch.float64)
    kt = token_intrinsics(k, PATCH)
    point = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
    pix = k @ point
    tok = kt @ point
    torch.testing.assert_close(tok[:2] / tok[2], pix[:2] / pix[2] / PATCH - 0.5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_camera_rays_unit_and_centre(dtype: torch.dtype) -> None:
    k = torch.tensor(K, dtype=dtype)
    rays = camera_rays(k, 3, 5, PATCH)
    assert rays.shape == (3, 5, 3) and rays.dtype == dtype
    torch.testing.assert_close(rays.norm(dim=-1), torch.ones(3, 5, dtype=dtype))
    torch.testing.assert_close(rays[1, 2], torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
    # Token (0, 4): pixel (72, 8) -> normalised ((72 - 40) / 32, (8 - 24) / 16) = (1, -1).
    s = 1.0 / math.sqrt(3.0)
    torch.testing.assert_close(rays[0, 4], torch.tensor([s, -s, s], dtype=dtype))
    assert (rays[..., 2] > 0).all()


def test_camera_rays_batched_per_camera_intrinsics() -> None:
    k = torch.tensor(K).expand(2, 3, 3).clone()
    k[1, 0, 0] = 64.0
    rays = camera_rays(k, 3, 5, PATCH)
    assert rays.shape == (2, 3, 5, 3)
    # A longer focal length halves the x slope of the same token.
    slope = rays[..., 0] / rays[..., 2]
    torch.testing.assert_close(slope[1], slope[0] / 2)


@pytest.mark.parametrize("dtype", DTYPES)
def test_lift_depth_hand_worked(dtype: torch.dtype) -> None:
    k, c2e = _rig(dtype)
    depth = torch.full((1, 2, 3, 5), 10.0, dtype=dtype)
    pts = lift_depth(depth, k, c2e, PATCH)
    assert pts.shape == (1, 2, 3, 5, 3) and pts.dtype == dtype
    origin = torch.tensor([1.0, 0.5, 1.5], dtype=dtype)
    # Principal-point token of the left camera: 10 m along +y from (0, 1, 1.5).
    torch.testing.assert_close(
        pts[0, 0, 1, 2], torch.tensor([0.0, 11.0, 1.5], dtype=dtype) - origin
    )
    # Token (0, 4) is normalised (1, -1): 10 m right (ego +x) and 10 m up (ego +z).
    torch.testing.assert_close(
        pts[0, 0, 0, 4], torch.tensor([10.0, 11.0, 11.5], dtype=dtype) - origin
    )
    # Front camera, same token: right is ego -y, up is +z, forward +x from (2, 0, 1.5).
    torch.testing.assert_close(
        pts[0, 1, 0, 4], torch.tensor([12.0, -10.0, 11.5], dtype=dtype) - origin
    )
    # An explicit origin replaces the centroid.
    zero = torch.zeros(3, dtype=dtype)
    torch.testing.assert_close(
        lift_depth(depth, k, c2e, PATCH, origin=zero)[0, 1, 1, 2],
        torch.tensor([12.0, 0.0, 1.5], dtype=dtype),
    )


def test_lift_depth_projects_back_to_token_centres() -> None:
    torch.manual_seed(0)
    k, c2e = _rig(torch.float64)
    k[0, 1, 0, 1] = 3.0  # a skewed second camera
    depth = 1.0 + 50.0 * torch.rand(1, 2, 3, 5, dtype=torch.float64)
    pts = lift_depth(depth, k, c2e, PATCH, origin=torch.zeros(1, 3, dtype=torch.float64))
    ego_to_cam = torch.linalg.inv(c2e)[0]  # (2, 4, 4)
    cam = (
        torch.einsum("nij,nhwj->nhwi", ego_to_cam[:, :3, :3], pts[0])
        + ego_to_cam[:, None, None, :3, 3]
    )
    torch.testing.assert_close(cam[..., 2], depth[0])
    tok = torch.einsum("nij,nhwj->nhwi", token_intrinsics(k[0], PATCH), cam)
    ii, jj = torch.meshgrid(
        torch.arange(3, dtype=torch.float64), torch.arange(5, dtype=torch.float64), indexing="ij"
    )
    torch.testing.assert_close(tok[..., 0] / tok[..., 2], jj.expand(2, 3, 5))
    torch.testing.assert_close(tok[..., 1] / tok[..., 2], ii.expand(2, 3, 5))
    # The lifted point lies on the token's ray.
    rays = camera_rays(k[0], 3, 5, PATCH)
    torch.testing.assert_close(cam / cam.norm(dim=-1, keepdim=True), rays)


def test_lift_depth_gradcheck() -> None:
    torch.manual_seed(0)
    k, c2e = _rig(torch.float64)
    k = k.clone().requires_grad_()
    c2e = c2e.clone().requires_grad_()
    depth = (1.0 + torch.rand(1, 2, 2, 3, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda d, kk, m: lift_depth(d, kk, m, 4), (depth, k, c2e))


def test_lift_depth_promotes_dtypes() -> None:
    k, c2e = _rig(torch.float32)
    depth = torch.ones(1, 2, 3, 5, dtype=torch.float64)
    assert lift_depth(depth, k, c2e, PATCH).dtype == torch.float64


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"depth": torch.ones(2, 3, 5)}, ValueError, "depth"),
        ({"depth": torch.ones(1, 2, 3, 5, dtype=torch.int64)}, TypeError, "depth"),
        ({"intrinsics": torch.ones(1, 2, 3, 4)}, ValueError, "intrinsics"),
        ({"intrinsics": torch.ones(1, 3, 3, 3)}, ValueError, "intrinsics"),
        ({"cam_to_ego": torch.ones(1, 2, 3, 4)}, ValueError, "cam_to_ego"),
        ({"cam_to_ego": torch.ones(2, 2, 4, 4)}, ValueError, "cam_to_ego"),
        ({"patch": 0}, ValueError, "patch"),
        ({"patch": 16.0}, TypeError, "patch"),
        ({"origin": torch.zeros(2, 3)}, ValueError, "origin"),
        ({"origin": [0.0, 0.0, 0.0]}, TypeError, "origin"),
    ],
)
def test_lift_depth_rejects_bad_arguments(kwargs: dict, error: type, match: str) -> None:
    k, c2e = _rig(torch.float32)
    args = {"depth": torch.ones(1, 2, 3, 5), "intrinsics": k, "cam_to_ego": c2e, "patch": PATCH}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        lift_depth(**args)


def test_other_functions_reject_bad_arguments() -> None:
    with pytest.raises(ValueError, match="cam_to_ego"):
        rig_origin(torch.eye(4))
    with pytest.raises(ValueError, match="cam_to_ego"):
        rig_origin(torch.ones(2, 3, 3))
    with pytest.raises(ValueError, match="intrinsics"):
        token_intrinsics(torch.ones(4, 4), 16)
    with pytest.raises(TypeError, match="intrinsics"):
        camera_rays(torch.eye(3, dtype=torch.int32), 2, 2, 16)
    with pytest.raises(ValueError, match="Wp"):
        camera_rays(torch.eye(3), 2, 0, 16)
