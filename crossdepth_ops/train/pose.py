"""Pose network: the front camera's ego motion between two frames, propagated to the rig.

A ResNet18 encoder over the front camera's target and source frames stacked on the channels
(6 inputs) and a small convolutional decoder give an axis-angle rotation and a translation,
the target -> source transform of the front camera. The ego motion and every other camera's
motion follow through the extrinsics: with C_n = cam_to_ego of camera n,
ego motion M = C_f T_f inv(C_f) and T_n = inv(C_n) M C_n.

The ResNet18 is written here rather than taken from torchvision: torchvision is not a
dependency of this package and its builds are tied to one torch release each, so it does not
import beside the torch in use. It keeps torchvision's parameter names, so an ImageNet
``resnet18`` state_dict saved to a local file loads into it (``PoseNet.load_weights``);
nothing is downloaded.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import nn

__all__ = [
    "PoseDecoder",
    "PoseNet",
    "ResNet18Encoder",
    "ego_motion_from_camera",
    "propagate_to_rig",
    "transform_from_vector",
]

# Scale of the decoder's output: the first motions are about 0.01 rad and 0.01 m, near the
# identity, as in Monodepth2's pose decoder.
_OUTPUT_SCALE = 0.01
# Monodepth2's input normalisation of its pose encoder.
_MEAN, _STD = 0.45, 0.225


class _BasicBlock(nn.Module):
    """ResNet basic block (two 3 x 3 convolutions and a residual), torchvision's names."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + skip)


class ResNet18Encoder(nn.Module):
    """ResNet18 trunk without the classifier.

    forward(x (B, in_channels, H, W)) -> (B, 512, ceil(H / 32), ceil(W / 32)) features.
    """

    def __init__(self, in_channels: int = 6) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (64, 128, 256, 512)
        cin = 64
        for i, cout in enumerate(widths):
            stride = 1 if i == 0 else 2
            block = nn.Sequential(_BasicBlock(cin, cout, stride), _BasicBlock(cout, cout, 1))
            setattr(self, f"layer{i + 1}", block)
            cin = cout
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class PoseDecoder(nn.Module):
    """Monodepth2's pose decoder for one frame pair.

    forward(features (B, 512, h, w)) -> (B, 6): axis-angle (3) then translation (3), scaled
    by 0.01 so that training starts near the identity motion.
    """

    def __init__(self, channels: int = 512, hidden: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return _OUTPUT_SCALE * self.net(features).mean((2, 3))


def transform_from_vector(vec: torch.Tensor) -> torch.Tensor:
    """(B, 6) axis-angle + translation -> (B, 4, 4) rigid transforms x -> R x + t, in at least
    float32 (a bf16 network output under autocast would otherwise give a bf16 rotation)."""
    if vec.dim() != 2 or vec.shape[1] != 6:
        raise ValueError(f"vec must have shape (B, 6), got {tuple(vec.shape)}")
    vec = vec.to(torch.promote_types(vec.dtype, torch.float32))
    with torch.autocast(vec.device.type, enabled=False):
        return _transform(vec)


def _transform(vec: torch.Tensor) -> torch.Tensor:
    out = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype, device=vec.device)
    out[:, :3, :3] = axis_angle_to_rotation_matrix(vec[:, :3])
    out[:, :3, 3] = vec[:, 3:]
    out[:, 3, 3] = 1.0
    return out


def ego_motion_from_camera(camera_motion: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """Ego motion from one camera's motion: M = C T inv(C).

    Args:
        camera_motion: (B, 4, 4) target -> source transform of a camera.
        cam_to_ego: (B, 4, 4) that camera's extrinsics C.

    Returns:
        (B, 4, 4) target-ego -> source-ego transform.
    """
    return cam_to_ego @ camera_motion @ torch.linalg.inv(cam_to_ego)


def propagate_to_rig(
    camera_motion: torch.Tensor, cam_to_ego: torch.Tensor, camera: int = 0
) -> torch.Tensor:
    """Every camera's target -> source transform from camera ``camera``'s.

    Args:
        camera_motion: (B, 4, 4) target -> source transform of camera ``camera``.
        cam_to_ego: (B, N, 4, 4) extrinsics of the rig (fixed on the vehicle).
        camera: index of the camera whose motion is given (the front camera, 0).

    Returns:
        (B, N, 4, 4) T_n = inv(C_n) M C_n with M = ``ego_motion_from_camera``.
    """
    if cam_to_ego.dim() != 4 or cam_to_ego.shape[-2:] != (4, 4):
        raise ValueError(f"cam_to_ego must have shape (B, N, 4, 4), got {tuple(cam_to_ego.shape)}")
    if not 0 <= camera < cam_to_ego.shape[1]:
        raise ValueError(f"camera must index one of {cam_to_ego.shape[1]} cameras, got {camera}")
    ego = ego_motion_from_camera(camera_motion, cam_to_ego[:, camera])
    return torch.linalg.inv(cam_to_ego) @ ego[:, None] @ cam_to_ego


class PoseNet(nn.Module):
    """Front-camera ego motion between a target and a source frame.

    forward(target (B, 3, H, W), source (B, 3, H, W)) -> (B, 4, 4) target -> source
    transform of that camera (images RGB in [0, 1]).

    Args:
        weights: a local file (``torch.save``) or mapping to load with ``load_weights``.
    """

    def __init__(self, weights: str | os.PathLike | Mapping[str, torch.Tensor] | None = None):
        super().__init__()
        self.encoder = ResNet18Encoder(in_channels=6)
        self.decoder = PoseDecoder()
        if weights is not None:
            self.load_weights(weights)

    def forward(self, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        if target.dim() != 4 or target.shape[1] != 3 or source.shape != target.shape:
            raise ValueError(
                "target and source must both have shape (B, 3, H, W), got "
                f"{tuple(target.shape)} and {tuple(source.shape)}"
            )
        x = (torch.cat([target, source], dim=1) - _MEAN) / _STD
        return transform_from_vector(self.decoder(self.encoder(x)))

    def load_weights(self, weights: str | os.PathLike | Mapping[str, torch.Tensor]) -> None:
        """Load a PoseNet state_dict, or a torchvision-named ResNet18's into the encoder.

        A ResNet18 state_dict (keys ``conv1.weight``, ``layer1.0.conv1.weight``, ...; ``fc.*``
        ignored) fills the encoder only; a 3-channel ``conv1`` is repeated over both frames
        and halved, so the pair of identical frames gives the ImageNet features.

        Args:
            weights: a local file written by ``torch.save`` (read with weights_only) or a
                mapping of tensors.
        """
        if isinstance(weights, (str, os.PathLike)):
            weights = torch.load(weights, map_location="cpu", weights_only=True)
        if not isinstance(weights, Mapping):
            raise TypeError(f"weights must be a path or a mapping, got {type(weights).__name__}")
        if any(k.startswith(("encoder.", "decoder.")) for k in weights):
            self.load_state_dict(weights)
            return
        state = {k: v for k, v in weights.items() if not k.startswith("fc.")}
        conv1 = state.get("conv1.weight")
        if conv1 is not None and conv1.shape[1] == 3:
            state["conv1.weight"] = torch.cat([conv1, conv1], dim=1) / 2.0
        self.encoder.load_state_dict(state)
