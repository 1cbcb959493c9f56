"""crossdepth_ops.train.data and make_rig(ego_poses=...): sequences the photometric losses fit."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("kornia")

from crossdepth_ops.rigs import _sample_scene, make_rig  # noqa: E402
from crossdepth_ops.train import losses  # noqa: E402
from crossdepth_ops.train.data import make_sequence, texture  # noqa: E402


@pytest.fixture(scope="module")
def seq():
    return make_sequence(3, "2x", seed=0)


def test_identity_ego_pose_is_the_static_rig() -> None:
    a = make_rig("paper", 1, seed=3)
    b = make_rig("paper", 1, seed=3, ego_poses=[(0.0, 0.0, 0.0)])
    assert torch.equal(a.depth, b.depth) and torch.equal(a.points, b.points)


def test_turned_ego_front_camera_sees_what_front_left_saw() -> None:
    # DDAD's front and front-left cameras differ only by 55 degrees of yaw: turning the ego
    # by 55 degrees puts its front camera where the front-left camera was.
    base = make_rig("2x", 2, seed=1, patch=1, ego_poses=[(0.0, 0.0, 0.0), (0.0, 0.0, 55.0)])
    torch.testing.assert_close(base.depth[1, 0], base.depth[0, 1], rtol=1e-4, atol=1e-4)
    assert not torch.allclose(base.depth[1, 0], base.depth[0, 0])


@pytest.mark.parametrize(
    ("poses", "match"),
    [
        ([(0.0, 0.0, 0.0)], "n_frames"),
        ([(0.0, 0.0), (1.0, 0.0)], "triples"),
        ([1.0, 2.0], "triples"),
        ([(0.0, 0.0, 0.0), (100.0, 0.0, 0.0)], r"ego_poses\[1\]"),
    ],
)
def test_bad_ego_poses(poses: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rig("paper", 2, ego_poses=poses)


def test_ego_pose_inside_a_box_is_rejected() -> None:
    _, boxes = _sample_scene(0)  # the scene make_rig(seed=0, ego_poses=...) uses
    x, y = boxes[-1, :2].tolist()  # a building, 6-25 m tall: above every camera
    with pytest.raises(ValueError, match="inside a box"):
        make_rig("paper", 1, seed=0, ego_poses=[(x, y, 0.0)])


def test_sequence_shapes_and_range(seq) -> None:
    b, n, h, w = 3, 6, 48, 80
    assert seq.images.shape == (b, n, 3, h, w) and seq.depth.shape == (b, n, 1, h, w)
    assert seq.intrinsics.shape == (b, n, 3, 3) and seq.cam_to_ego.shape == (b, n, 4, 4)
    assert seq.ego_to_world.shape == (b, 4, 4)
    assert seq.images.min() >= 0 and seq.images.max() <= 1 and seq.images.std() > 0.1
    # One metre per frame along the arc, the middle frame at the origin.
    torch.testing.assert_close(seq.ego_to_world[1], torch.eye(4))
    step = seq.ego_motion(1, 2)[:3, 3].norm()
    assert step.item() == pytest.approx(1.0, abs=1e-3)


def test_texture_is_a_function_of_the_point() -> None:
    p = torch.randn(4, 5, 3) * 20
    torch.testing.assert_close(texture(p)[2, 3], texture(p[2:3, 3:4])[0, 0])
    assert not torch.allclose(texture(p, seed=1), texture(p, seed=0))


def _gt_warp(seq, tf: int, tc: int, sf: int, sc: int, scale: float = 1.0):
    """Warp (sf, sc) into (tf, tc) with scaled GT depth: pe, valid, visible."""
    pose = losses.relative_pose(
        seq.cam_to_ego[tf, tc], seq.cam_to_ego[sf, sc], seq.ego_motion(tf, sf)
    )[None]
    k_t, k_s = seq.intrinsics[tf, tc][None], seq.intrinsics[sf, sc][None]
    depth = seq.depth[tf, tc][None] * scale
    warped, valid = losses.inverse_warp(seq.images[sf, sc][None], depth, k_t, k_s, pose)
    # Visible: the source's own depth where the point lands matches the point's source z.
    src_depth, _ = losses.inverse_warp(seq.depth[sf, sc][None], depth, k_t, k_s, pose)
    h, w = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)]).view(3, -1)
    pts = torch.linalg.inv(k_t[0]) @ pix * depth.view(1, -1)
    z = (pose[0, :3, :3] @ pts + pose[0, :3, 3:])[2].view(1, 1, h, w)
    visible = valid & ((src_depth - z).abs() < 0.05 * z)
    return losses.photometric_error(warped, seq.images[tf, tc][None]), valid, visible


@pytest.mark.parametrize(
    ("source", "min_visible"),
    [((0, 0), 0.9), ((2, 0), 0.6), ((1, 1), 0.05), ((0, 5), 0.05)],
    ids=["temporal-prev", "temporal-next", "spatial", "spatio-temporal"],
)
def test_gt_warp_reproduces_target(seq, source: tuple[int, int], min_visible: float) -> None:
    # Target: front camera of the middle frame.
    pe, valid, visible = _gt_warp(seq, 1, 0, *source)
    assert visible.float().mean() > min_visible
    assert pe[visible].mean() < 0.02
    identity = losses.photometric_error(seq.images[source][None], seq.images[1, 0][None])
    assert identity.mean() > 0.1  # the views differ: a small error means the warp is right
    for scale in (0.7, 1.3):  # wrong depth: few pixels stay visible and the error grows
        pe_bad, valid_bad, _ = _gt_warp(seq, 1, 0, *source, scale=scale)
        assert pe_bad[valid_bad].mean() > 2.0 * pe[valid].mean()


def test_surround_losses_prefer_gt_depth(seq) -> None:
    context = [(seq.images[f][None], seq.ego_motion(1, f)[None]) for f in (0, 2)]
    args = (seq.intrinsics[1:2], seq.cam_to_ego[1:2], context)
    gt = losses.surround_losses(seq.images[1:2], seq.depth[1:2], *args)
    for scale in (0.6, 1.6):
        bad = losses.surround_losses(seq.images[1:2], seq.depth[1:2] * scale, *args)
        for name in ("temporal", "spatial", "spatio_temporal", "total"):
            assert bad[name] > gt[name], (name, scale)
