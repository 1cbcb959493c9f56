"""crossdepth_ops.train.losses, each term against an independent computation."""

from __future__ import annotations

import importlib
import math
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("kornia")

from crossdepth_ops.train import losses  # noqa: E402

C1 = 0.01**2  # SSIM's stabiliser for max_val = 1


def _k(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _pose(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c  # about the camera's y axis
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def test_ssim_of_itself_is_one_and_constant_images_match_formula() -> None:
    torch.manual_seed(0)
    x = torch.rand(2, 3, 9, 11, dtype=torch.float64)
    torch.testing.assert_close(losses.photometric_error(x, x), torch.zeros(2, 1, 9, 11).double())
    # Constant images a and b: no variance, SSIM = (2ab + C1) / (a^2 + b^2 + C1).
    a, b = 0.2, 0.7
    pa, pb = torch.full((1, 3, 5, 6), a).double(), torch.full((1, 3, 5, 6), b).double()
    ssim = (2 * a * b + C1) / (a * a + b * b + C1)
    expected = 0.85 / 2 * (1 - ssim) + 0.15 * abs(a - b)
    torch.testing.assert_close(
        losses.photometric_error(pa, pb), torch.full((1, 1, 5, 6), expected).double()
    )
    with pytest.raises(ValueError, match="same shape"):
        losses.photometric_error(pa, pb[..., :5])


def test_warp_identity_returns_image() -> None:
    torch.manual_seed(1)
    img = torch.rand(2, 3, 6, 8, dtype=torch.float64)
    k = _k(7.0, 6.0, 4.0, 3.0).expand(2, 3, 3)
    depth = 1.0 + torch.rand(2, 1, 6, 8, dtype=torch.float64)
    warped, valid = losses.inverse_warp(img, depth, k, k, torch.eye(4).double().expand(2, 4, 4))
    torch.testing.assert_close(warped, img)
    assert valid.all()


def test_warp_translation_shifts_plane_by_disparity() -> None:
    # Source camera 0.4 m to the right: a plane at 2 m moves fx * b / Z = 2 pixels left.
    torch.manual_seed(2)
    img = torch.rand(1, 3, 5, 9, dtype=torch.float64)
    k = _k(10.0, 10.0, 4.5, 2.5)[None]
    depth = torch.full((1, 1, 5, 9), 2.0, dtype=torch.float64)
    warped, valid = losses.inverse_warp(img, depth, k, k, _pose(0.0, (-0.4, 0.0, 0.0))[None])
    torch.testing.assert_close(warped[..., 2:], img[..., :-2])
    assert valid[..., 2:].all() and not valid[..., :2].any()


def test_warp_matches_direct_projection() -> None:
    # Rotation, translation and a different source camera; a source linear in the pixel
    # coordinates makes bilinear sampling exact, so warped = that plane at the projection.
    h, w = 7, 10
    kt, ks = _k(8.0, 9.0, 5.2, 3.4), _k(12.0, 11.0, 4.6, 3.7)
    pose = _pose(0.1, (0.2, -0.1, 0.3))
    rng = np.random.default_rng(3)
    depth = torch.from_numpy(rng.uniform(3.0, 6.0, (1, 1, h, w)))
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    coef = np.array([[0.03, -0.02, 0.4], [0.01, 0.04, 0.1], [-0.02, 0.01, 0.7]])
    src = np.stack([c[0] * xs + c[1] * ys + c[2] for c in coef])[None]
    warped, valid = losses.inverse_warp(
        torch.from_numpy(src), depth, kt[None], ks[None], pose[None]
    )
    kt_inv, ks_np, p = np.linalg.inv(kt.numpy()), ks.numpy(), pose.numpy()
    for i in range(h):
        for j in range(w):
            x = kt_inv @ np.array([j + 0.5, i + 0.5, 1.0]) * depth[0, 0, i, j].item()
            q = ks_np @ (p[:3, :3] @ x + p[:3, 3])
            u, v = q[0] / q[2], q[1] / q[2]
            inside = 0 <= u <= w and 0 <= v <= h
            assert bool(valid[0, 0, i, j]) == inside
            # Inside the outer half-pixel ring the sample is clamped to the border value.
            if 0.5 <= u <= w - 0.5 and 0.5 <= v <= h - 0.5:
                expect = coef[:, 0] * u + coef[:, 1] * v + coef[:, 2]
                np.testing.assert_allclose(warped[0, :, i, j].numpy(), expect, atol=1e-9)


def test_warp_bf16_depth_keeps_float32_geometry() -> None:
    # A 0.4 m baseline at 2 m and fx = 10 is a 2-pixel shift; bf16 depth is exact here, and
    # the geometry must not round the pixel coordinates to bf16 (spacing 0.25 near 40).
    torch.manual_seed(6)
    img = torch.rand(1, 3, 5, 60)
    k = _k(10.0, 10.0, 30.0, 2.5).float()[None]
    depth = torch.full((1, 1, 5, 60), 2.0, dtype=torch.bfloat16)
    pose = _pose(0.0, (-0.4, 0.0, 0.0)).float()[None]
    warped, valid = losses.inverse_warp(img, depth, k, k, pose)
    torch.testing.assert_close(warped[..., 2:], img[..., :-2])
    assert valid[..., 2:].all() and not valid[..., :2].any()


def test_warp_behind_camera_is_invalid() -> None:
    k = _k(5.0, 5.0, 2.0, 2.0)[None]
    depth = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    _, valid = losses.inverse_warp(
        torch.rand(1, 3, 4, 4).double(), depth, k, k, _pose(0.0, (0.0, 0.0, -2.0))[None]
    )
    assert not valid.any()
    with pytest.raises(ValueError, match="target_to_source"):
        losses.inverse_warp(torch.rand(1, 3, 4, 4).double(), depth, k, k, torch.eye(4)[None, :3])


def test_relative_pose_maps_points_between_cameras() -> None:
    torch.manual_seed(4)
    cam_n, cam_m = _pose(0.3, (1.0, 0.5, 1.5)), _pose(-0.7, (-0.2, 1.0, 1.4))
    ego_t, ego_s = _pose(0.05, (3.0, 0.0, 0.0)), _pose(-0.02, (2.0, 0.1, 0.0))
    world = torch.cat([torch.randn(5, 3).double() * 10, torch.ones(5, 1).double()], -1).T
    in_target = torch.linalg.inv(ego_t @ cam_n) @ world
    in_source = torch.linalg.inv(ego_s @ cam_m) @ world
    motion = torch.linalg.inv(ego_s) @ ego_t
    torch.testing.assert_close(losses.relative_pose(cam_n, cam_m, motion) @ in_target, in_source)
    same_frame = torch.linalg.inv(ego_t @ cam_m) @ world
    torch.testing.assert_close(losses.relative_pose(cam_n, cam_m) @ in_target, same_frame)


def test_min_reprojection_hand_computed() -> None:
    # Two sources over a 1 x 4 image.
    e = torch.tensor([[0.5, 0.2, 0.9, 0.4], [0.3, 0.6, 0.8, 0.7]]).view(2, 1, 1, 1, 4)
    v = torch.tensor([[True, True, False, False], [True, False, False, True]]).view(2, 1, 1, 1, 4)
    loss, keep = losses.min_reprojection(e, v)
    # Per-pixel minima over valid sources: 0.3, 0.2, none, 0.7.
    assert keep.flatten().tolist() == [True, True, False, True]
    torch.testing.assert_close(loss, torch.tensor((0.3 + 0.2 + 0.7) / 3))
    identity = torch.tensor([0.25, 0.5, 0.1, 0.7]).view(1, 1, 1, 1, 4)
    loss, keep = losses.min_reprojection(e, v, identity)  # ties go to identity (0.7)
    assert keep.flatten().tolist() == [False, True, False, False]
    torch.testing.assert_close(loss, torch.tensor(0.2))
    mask = torch.tensor([True, False, True, True]).view(1, 1, 1, 4)
    loss, keep = losses.min_reprojection(e, v, None, mask)
    torch.testing.assert_close(loss, torch.tensor(0.5))
    loss, keep = losses.min_reprojection(e, torch.zeros_like(v))
    assert loss.item() == 0.0 and not keep.any()


def test_smoothness_matches_loop() -> None:
    rng = np.random.default_rng(5)
    depth = rng.uniform(1.0, 4.0, (2, 1, 4, 5))
    image = rng.uniform(0.0, 1.0, (2, 3, 4, 5))
    d = 1.0 / depth
    d = d / d.mean(axis=(2, 3), keepdims=True)
    gx, gy = [], []
    for b in range(2):
        for i in range(4):
            for j in range(5):
                if j + 1 < 5:
                    wx = np.exp(-np.abs(image[b, :, i, j + 1] - image[b, :, i, j]).mean())
                    gx.append(abs(d[b, 0, i, j + 1] - d[b, 0, i, j]) * wx)
                if i + 1 < 4:
                    wy = np.exp(-np.abs(image[b, :, i + 1, j] - image[b, :, i, j]).mean())
                    gy.append(abs(d[b, 0, i + 1, j] - d[b, 0, i, j]) * wy)
    got = losses.smoothness_loss(torch.from_numpy(depth), torch.from_numpy(image))
    assert got.item() == pytest.approx(np.mean(gx) + np.mean(gy), rel=1e-10)
    # Scale-invariant through the mean normalisation; a constant depth costs nothing.
    scaled = losses.smoothness_loss(torch.from_numpy(depth * 7.0), torch.from_numpy(image))
    assert scaled.item() == pytest.approx(got.item(), rel=1e-10)
    flat = losses.smoothness_loss(torch.full((1, 1, 4, 5), 3.0), torch.rand(1, 3, 4, 5))
    assert flat.item() == 0.0


def test_total_loss_weights() -> None:
    t = [torch.tensor(v) for v in (1.0, 2.0, 3.0, 4.0)]
    assert losses.total_loss(*t).item() == pytest.approx(1 + 0.03 * 2 + 0.1 * 3 + 0.1 * 4)
    w = losses.LossWeights(spatial=1.0, spatio_temporal=0.0, smoothness=2.0)
    assert losses.total_loss(*t, weights=w).item() == pytest.approx(1 + 2 + 8)


def test_surround_losses_zero_for_static_constant_world_and_grad() -> None:
    # A uniform grey world: every warp reproduces the target, so every photometric term is
    # 0; the smoothness term still gives depth a gradient.
    b, n, h, w = 1, 3, 6, 8
    images = torch.full((b, n, 3, h, w), 0.5)
    depth = (2.0 + torch.rand(b, n, 1, h, w)).requires_grad_()
    k = _k(6.0, 6.0, 4.0, 3.0).float().expand(b, n, 3, 3)
    cams = torch.stack([_pose(2 * math.pi * c / n, (0.0, 0.0, 0.0)) for c in range(n)]).float()
    motion = _pose(0.0, (0.0, 0.0, 0.5)).float()[None]
    out = losses.surround_losses(images, depth, k, cams[None], [(images, motion)])
    assert set(out) == {"temporal", "spatial", "spatio_temporal", "smoothness", "total"}
    for name in ("temporal", "spatial", "spatio_temporal"):
        assert out[name].abs().item() < 1e-6, name
    out["total"].backward()
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    masked = losses.surround_losses(
        images * torch.rand_like(images),
        depth,
        k,
        cams[None],
        [(images, motion)],
        mask=torch.zeros(b, n, 1, h, w, dtype=torch.bool),
    )
    for name in ("temporal", "spatial", "spatio_temporal"):
        assert masked[name].item() == 0.0, name
    with pytest.raises(ValueError, match="context"):
        losses.surround_losses(images, depth, k, cams[None], [])


def test_missing_kornia_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "kornia", None)  # what importlib sees without kornia
    monkeypatch.delitem(sys.modules, "crossdepth_ops.train")
    with pytest.raises(ImportError, match=r"crossdepth_ops\[train\]"):
        importlib.import_module("crossdepth_ops.train")
