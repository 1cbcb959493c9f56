"""crossdepth_ops.metrics against hand-worked values."""

from __future__ import annotations

import math

import pytest
import torch

from crossdepth_ops.metrics import (
    EVAL_RANGES,
    abs_rel,
    compute_depth_metrics,
    delta_accuracy,
    depth_consistency,
    rmse,
)

# OpenCV camera looking along ego +x: columns are the camera's right, down, forward axes.
_FORWARD = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


def _pose(rot: torch.Tensor, centre: tuple[float, float, float]) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = rot
    m[:3, 3] = torch.tensor(centre, dtype=torch.float64)
    return m


def _intrinsics(f: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_depth_metrics_hand_worked() -> None:
    pred = torch.tensor([[[2.0, 4.0]]])
    gt = torch.tensor([[[1.0, 4.0]]])
    m = compute_depth_metrics(pred, gt, max_depth=80.0)
    assert m["abs_rel"] == pytest.approx(0.5)
    assert m["sq_rel"] == pytest.approx(0.5)
    assert m["rmse"] == pytest.approx(math.sqrt(0.5))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(2.0) ** 2 / 2))
    # ratios 2 and 1: only the second is inside 1.25, 1.5625 and 1.953125.
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((0.5, 0.5, 0.5))
    assert abs_rel(pred[gt > 0], gt[gt > 0]).item() == pytest.approx(0.5)
    assert rmse(pred.flatten(), gt.flatten()).item() == pytest.approx(math.sqrt(0.5))
    assert delta_accuracy(torch.tensor([1.5]), torch.tensor([1.0]), 2).item() == 1.0


def test_range_mask_clamp_and_per_image_mean() -> None:
    # Image 0: pixels with gt 0 (no return) and 300 m (beyond DDAD's 200 m) are left out;
    # the 250 m prediction is clamped to 200 m. Image 1: one pixel, abs_rel 1.
    pred = torch.tensor([[[250.0, 5.0, 7.0, 1.0]], [[20.0, 1.0, 1.0, 1.0]]])
    gt = torch.tensor([[[100.0, 0.0, 300.0, 1.0]], [[10.0, 0.0, 0.0, 0.0]]])
    lo, hi = EVAL_RANGES["ddad"]
    m = compute_depth_metrics(pred, gt, min_depth=lo, max_depth=hi)
    # Image 0: |200 - 100| / 100 = 1 and 0 -> 0.5; image 1: 1. Mean over images 0.75
    # (pooling the three pixels would give 2/3).
    assert m["abs_rel"] == pytest.approx(0.75)
    assert m["rmse"] == pytest.approx((math.sqrt(100.0**2 / 2) + 10.0) / 2)
    nus = compute_depth_metrics(pred, gt, max_depth=EVAL_RANGES["nuscenes"][1])
    assert nus["abs_rel"] == pytest.approx((0.0 + 1.0) / 2)  # 100 m is outside 0-80 m


def test_median_scaling_and_mask() -> None:
    gt = torch.tensor([[[1.0, 2.0, 4.0, 8.0]]])
    m = compute_depth_metrics(3.0 * gt, gt, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert m["a1"] == 1.0
    assert compute_depth_metrics(3.0 * gt, gt)["abs_rel"] == pytest.approx(2.0)
    mask = torch.tensor([[[True, False, False, False]]])
    pred = torch.tensor([[[1.0, 9.0, 9.0, 9.0]]])
    assert compute_depth_metrics(pred, gt, mask=mask)["abs_rel"] == 0.0
    assert math.isnan(compute_depth_metrics(pred, torch.zeros_like(gt))["abs_rel"])


def test_depth_metrics_bad_inputs() -> None:
    with pytest.raises(ValueError, match="same shape"):
        compute_depth_metrics(torch.ones(1, 2, 3), torch.ones(1, 3, 2))
    with pytest.raises(TypeError, match="gt"):
        compute_depth_metrics(torch.ones(2, 2), torch.ones(2, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="min_depth < max_depth"):
        compute_depth_metrics(torch.ones(2, 2), torch.ones(2, 2), min_depth=5.0, max_depth=1.0)


def test_depth_consistency_same_pose_hand_worked() -> None:
    # Two identical cameras: every pixel corresponds to itself. 2x2 image, f = 2, principal
    # point at the centre: pixel centres have normalised coordinates +-0.25, ray length
    # s = sqrt(1 + 2 * 0.25^2) for every pixel.
    k = _intrinsics(2.0, 1.0, 1.0)
    intr = torch.stack([k, k])[None]
    c2e = torch.stack([_pose(_FORWARD, (0, 0, 0))] * 2)[None]
    ref = torch.full((1, 2, 2, 2), 10.0, dtype=torch.float64)
    pred = torch.tensor([[[[10.0, 20.0], [10.0, 10.0]], [[11.0, 12.0], [13.0, 14.0]]]])
    pred = pred.double()
    out = depth_consistency(pred, ref, intr, c2e, neighbours=[[1], [0]])
    s = math.sqrt(1.125)
    # e = (pred0 - pred1) * s = (-1, 8, -3, -4) * s at the four pixels, per direction.
    assert out["count_per_camera"] == [4, 4]
    assert out["count"] == 8
    assert out["mean_abs"] == pytest.approx(4.0 * s)
    assert out["rmse"] == pytest.approx(s * math.sqrt((1 + 64 + 9 + 16) / 4))
    assert out["mean_abs_per_camera"] == pytest.approx([4.0 * s, 4.0 * s])
    # The default ring of N = 2 is the same pair.
    assert depth_consistency(pred, ref, intr, c2e)["mean_abs"] == pytest.approx(4.0 * s)


def test_depth_consistency_baseline_and_visibility() -> None:
    # Camera 1 sits 1 m to the right of camera 0 (ego y = -1). 1x4 image, f = 10, depth 10:
    # the pixel grid shifts by exactly one column, so one pixel per direction falls outside.
    k = _intrinsics(10.0, 2.0, 0.5)
    intr = torch.stack([k, k])[None]
    c2e = torch.stack([_pose(_FORWARD, (0, 0, 0)), _pose(_FORWARD, (0, -1, 0))])[None]
    ref = torch.full((1, 2, 1, 4), 10.0, dtype=torch.float64)
    out = depth_consistency(ref, ref, intr, c2e, neighbours=[[1], [0]])
    assert out["count_per_camera"] == [3, 3]
    assert out["mean_abs"] == pytest.approx(0.0, abs=1e-9)  # the same points, seen twice
    # A neighbour looking backwards sees nothing: no pair, NaN.
    back = _FORWARD.clone()
    back[:, 0] *= -1  # right -> left
    back[:, 2] *= -1  # forward -> backward
    c2e_back = torch.stack([_pose(_FORWARD, (0, 0, 0)), _pose(back, (0, 0, 0))])[None]
    none = depth_consistency(ref, ref, intr, c2e_back, neighbours=[[1], [0]])
    assert none["count"] == 0 and math.isnan(none["mean_abs"]) and math.isnan(none["rmse"])
    # Invalid reference pixels are skipped.
    holes = ref.clone()
    holes[0, 0, 0, 1] = 0.0
    assert depth_consistency(ref, holes, intr, c2e, neighbours=[[1], [0]])["count_per_camera"] == [
        2,
        3,
    ]


def test_depth_consistency_bad_inputs() -> None:
    d = torch.ones(1, 3, 2, 2)
    k = torch.eye(3).expand(1, 3, 3, 3)
    t = torch.eye(4).expand(1, 3, 4, 4)
    with pytest.raises(ValueError, match="neighbours"):
        depth_consistency(d, d, k, t, neighbours=[[1], [0]])
    with pytest.raises(ValueError, match="neighbours"):
        depth_consistency(d, d, k, t, neighbours=[[0], [0], [1]])
    with pytest.raises(ValueError, match="ref_depth"):
        depth_consistency(d, torch.ones(1, 3, 2, 3), k, t)
    with pytest.raises(ValueError, match="intrinsics"):
        depth_consistency(d, d, torch.eye(3).expand(1, 2, 3, 3), t)
    with pytest.raises(TypeError, match="depth"):
        depth_consistency(d.long(), d, k, t)
