"""A few dozen steps of a tiny CrossDepthNet on a synthetic sequence lower the losses."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("kornia")

from crossdepth_ops.train import losses  # noqa: E402
from crossdepth_ops.train.data import make_sequence  # noqa: E402

from .helpers import tiny_crossdepth_net  # noqa: E402

STEPS = 40


def test_training_lowers_photometric_loss_and_abs_rel() -> None:
    torch.manual_seed(0)
    seq = make_sequence(3, "paper", seed=0)  # 24 x 40 images, ground-truth ego motion
    net = tiny_crossdepth_net(patch_size=8)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.999))
    images, k, cams, gt = seq.images[1:2], seq.intrinsics[1:2], seq.cam_to_ego[1:2], seq.depth[1:2]
    context = seq.context(1, (0, 2))
    weight = losses.LossWeights().smoothness

    def abs_rel(depth: torch.Tensor) -> float:
        return ((depth.detach() - gt).abs() / gt).mean().item()

    photometric, errors = [], []
    for _ in range(STEPS):
        depth = net(images, k, cams)
        terms = losses.surround_losses(images, depth, k, cams, context)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        photometric.append((terms["total"] - weight * terms["smoothness"]).item())
        errors.append(abs_rel(depth))
    assert sum(photometric[-5:]) / 5 < 0.7 * photometric[0], photometric
    assert min(errors[-5:]) < 0.2 * errors[0], errors
