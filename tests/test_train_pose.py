"""crossdepth_ops.train.pose: shapes, exact propagation through the rig, weights from a file."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("kornia")

from crossdepth_ops.rigs import make_rig  # noqa: E402
from crossdepth_ops.train import losses  # noqa: E402
from crossdepth_ops.train.pose import (  # noqa: E402
    PoseNet,
    ResNet18Encoder,
    ego_motion_from_camera,
    propagate_to_rig,
    transform_from_vector,
)


def test_shapes_and_small_initial_motion() -> None:
    torch.manual_seed(0)
    net = PoseNet().eval()
    t = net(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96))
    assert t.shape == (2, 4, 4)
    torch.testing.assert_close(t[:, 3], torch.tensor([[0.0, 0, 0, 1]] * 2))
    r = t[:, :3, :3]
    torch.testing.assert_close(r @ r.transpose(1, 2), torch.eye(3).expand(2, 3, 3))
    assert (t - torch.eye(4)).abs().max() < 0.1  # near the identity at initialisation
    assert ResNet18Encoder(6)(torch.rand(1, 6, 64, 96)).shape == (1, 512, 2, 3)
    with pytest.raises(ValueError, match="target and source"):
        net(torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 64))


def test_transform_from_vector_rotation_about_z() -> None:
    vec = torch.tensor([[0.0, 0.0, math.pi / 2, 1.0, 2.0, 3.0]], dtype=torch.float64)
    expected = torch.tensor(
        [[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], dtype=torch.float64
    )
    torch.testing.assert_close(transform_from_vector(vec)[0], expected)


def test_propagation_is_exact_for_known_ego_motion() -> None:
    cams = make_rig("paper", 1, seed=0).cam_to_ego.double()  # (1, 6, 4, 4)
    ego = transform_from_vector(torch.tensor([[0.01, -0.02, 0.08, 1.2, 0.3, -0.05]]).double())
    # Each camera's true motion, computed as relative_pose of the same camera across frames.
    truth = losses.relative_pose(cams, cams, ego[:, None].expand(1, 6, 4, 4))
    torch.testing.assert_close(propagate_to_rig(truth[:, 0], cams), truth)
    torch.testing.assert_close(propagate_to_rig(truth[:, 3], cams, camera=3), truth)
    torch.testing.assert_close(ego_motion_from_camera(truth[:, 2], cams[:, 2]), ego)
    with pytest.raises(ValueError, match="camera"):
        propagate_to_rig(truth[:, 0], cams, camera=6)


def test_state_dict_round_trip(tmp_path) -> None:
    torch.manual_seed(1)
    src = PoseNet().eval()
    path = tmp_path / "pose.pth"
    torch.save(src.state_dict(), path)
    dst = PoseNet(weights=path).eval()
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(dst(a, b), src(a, b))


def test_imagenet_resnet18_state_dict_fills_encoder(tmp_path) -> None:
    # A torchvision-named 3-channel ResNet18 with a classifier: conv1 is split over the two
    # frames, so a pair of equal frames gives that network's features.
    torch.manual_seed(2)
    rgb = ResNet18Encoder(in_channels=3).eval()
    state = dict(rgb.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    net = PoseNet(weights=path).eval()
    x = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(net.encoder(torch.cat([x, x], dim=1)), rgb(x), rtol=1e-4, atol=1e-5)
    del state["layer4.1.bn2.weight"]
    with pytest.raises(RuntimeError, match="layer4.1.bn2.weight"):
        PoseNet().load_weights(state)


def test_transform_from_vector_is_float32_for_a_bf16_vector() -> None:
    """Under bf16 autocast the pose decoder's output is bf16; the rigid transform is built in
    float32 from it, so the rotation is as orthonormal as float32 allows."""
    vec = torch.tensor([[0.3, -0.2, 0.1, 1.0, 2.0, -0.5]], dtype=torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        m = transform_from_vector(vec)
    assert m.dtype == torch.float32
    r = m[0, :3, :3]
    torch.testing.assert_close(r @ r.T, torch.eye(3), atol=1e-6, rtol=0)
