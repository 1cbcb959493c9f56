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


def test_depth_metrics_tell_the_formulas_apart() -> None:
    # gt != 1 and errors of different sizes: sq_rel divides by gt (not gt^2), rmse takes the
    # root of the mean (not the mean of roots).
    pred = torch.tensor([[[3.0, 8.0]]], dtype=torch.float64)
    gt = torch.tensor([[[2.0, 5.0]]], dtype=torch.float64)
    m = compute_depth_metrics(pred, gt)
    assert m["abs_rel"] == pytest.approx((1 / 2 + 3 / 5) / 2)
    assert m["sq_rel"] == pytest.approx((1 / 2 + 9 / 5) / 2)
    assert m["rmse"] == pytest.approx(math.sqrt((1 + 9) / 2))
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.5) ** 2 + math.log(1.6) ** 2) / 2))
    # max(pred / gt, gt / pred) = 1.1, 1.4, 1.8, 2.5: one ratio below 1.25, one between each
    # pair of thresholds (1.25, 1.5625, 1.953125), one above all three.
    pred = torch.tensor([[[2.2, 5.6, 9.0, 4.0]]], dtype=torch.float64)
    gt = torch.tensor([[[2.0, 4.0, 5.0, 10.0]]], dtype=torch.float64)
    m = compute_depth_metrics(pred, gt)
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((0.25, 0.5, 0.75))


def test_median_scaling_is_the_ratio_of_medians() -> None:
    # A prediction that is not proportional to gt: the median ratio 4 / 3 differs from the
    # mean ratio 6.2 / 11.4. Scaled: (8/3, 8/3, 4, 40/3, 160/3), relative errors
    # (5/3, 1/3, 0, 2/3, 7/3), mean 1.
    gt = torch.tensor([[[1.0, 2.0, 4.0, 8.0, 16.0]]], dtype=torch.float64)
    pred = torch.tensor([[[2.0, 2.0, 3.0, 10.0, 40.0]]], dtype=torch.float64)
    m = compute_depth_metrics(pred, gt, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(1.0)
    assert m["rmse"] == pytest.approx(
        math.sqrt(
            ((8 / 3 - 1) ** 2 + (8 / 3 - 2) ** 2 + 0 + (40 / 3 - 8) ** 2 + (160 / 3 - 16) ** 2) / 5
        )
    )
    # An even count: the median is the mean of the two middle values (3 and 3.5 here, as
    # numpy's), not the lower one; scale 6/7 gives relative errors (1, 2, 1, 8) / 7.
    gt = torch.tensor([[[1.0, 2.0, 4.0, 8.0]]], dtype=torch.float64)
    pred = torch.tensor([[[1.0, 3.0, 4.0, 20.0]]], dtype=torch.float64)
    m = compute_depth_metrics(pred, gt, median_scaling=True)
    assert m["abs_rel"] == pytest.approx(3 / 7)
    # Per image: two images with their own ratios (2 and 1/2) are both scaled exactly.
    gt = torch.tensor([[[1.0, 2.0, 3.0]], [[4.0, 5.0, 6.0]]], dtype=torch.float64)
    pred = gt * torch.tensor([2.0, 0.5], dtype=torch.float64).view(2, 1, 1)
    assert compute_depth_metrics(pred, gt, median_scaling=True)["abs_rel"] == pytest.approx(
        0.0, abs=1e-12
    )


def test_min_and_max_depth_filter_gt_and_clamp_pred() -> None:
    # (min, max) = (1, 10), both exclusive for gt: only gt 3 and 5 count. The predictions
    # there, 0.2 and 20, are clamped to 1 and 10: relative errors 2/3 and 1.
    gt = torch.tensor([[[0.5, 1.0, 3.0, 10.0, 12.0, 5.0]]], dtype=torch.float64)
    pred = torch.tensor([[[7.0, 7.0, 0.2, 7.0, 7.0, 20.0]]], dtype=torch.float64)
    m = compute_depth_metrics(pred, gt, min_depth=1.0, max_depth=10.0)
    assert m["abs_rel"] == pytest.approx((2 / 3 + 1) / 2)
    assert m["rmse"] == pytest.approx(math.sqrt((4 + 25) / 2))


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
    assert out["rmse_per_camera"] == pytest.approx([s * math.sqrt(90 / 4)] * 2)
    # The default ring of N = 2 is the same pair.
    assert depth_consistency(pred, ref, intr, c2e)["mean_abs"] == pytest.approx(4.0 * s)


def _same_pose_pair(b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics and poses (B, 2, ...) of two identical 2x2 cameras (f = 2, centred)."""
    k = _intrinsics(2.0, 1.0, 1.0)
    pose = _pose(_FORWARD, (0, 0, 0))
    return torch.stack([k, k]).expand(b, 2, 3, 3), torch.stack([pose, pose]).expand(b, 2, 4, 4)


def test_depth_consistency_pools_frames_of_a_batch() -> None:
    # Frame 0 as in the hand-worked test (e = (-1, 8, -3, -4) s); frame 1 agrees exactly
    # (e = 0), so only the second frame's own images may be compared with each other.
    intr, c2e = _same_pose_pair(2)
    ref = torch.full((2, 2, 2, 2), 10.0, dtype=torch.float64)
    pred = torch.tensor(
        [
            [[[10.0, 20.0], [10.0, 10.0]], [[11.0, 12.0], [13.0, 14.0]]],
            [[[30.0, 31.0], [32.0, 33.0]], [[30.0, 31.0], [32.0, 33.0]]],
        ],
        dtype=torch.float64,
    )
    out = depth_consistency(pred, ref, intr, c2e)
    s = math.sqrt(1.125)
    assert out["count_per_camera"] == [8, 8]
    assert out["mean_abs"] == pytest.approx(2.0 * s)
    assert out["rmse"] == pytest.approx(s * math.sqrt(2 * 90 / 16))
    assert out["rmse_per_camera"] == pytest.approx([s * math.sqrt(90 / 8)] * 2)


def test_depth_consistency_reference_range() -> None:
    # The reference depth of camera 0's pixel (0, 0) is 50 m, outside max_depth = 40 m (and
    # 0.5 m at pixel (1, 1) of camera 1 lies below min_depth = 1 m): their pairs are
    # skipped. Camera 0 keeps e = (8, -3, -4) s, camera 1 e = (1, -8, 3) s.
    intr, c2e = _same_pose_pair(1)
    ref = torch.full((1, 2, 2, 2), 10.0, dtype=torch.float64)
    ref[0, 0, 0, 0] = 50.0
    ref[0, 1, 1, 1] = 0.5
    pred = torch.tensor([[[[10.0, 20.0], [10.0, 10.0]], [[11.0, 12.0], [13.0, 14.0]]]])
    out = depth_consistency(pred.double(), ref, intr, c2e, min_depth=1.0, max_depth=40.0)
    s = math.sqrt(1.125)
    assert out["count_per_camera"] == [3, 3]
    assert out["mean_abs_per_camera"] == pytest.approx([5.0 * s, 4.0 * s])
    assert out["rmse_per_camera"] == pytest.approx([s * math.sqrt(89 / 3), s * math.sqrt(74 / 3)])
    assert out["mean_abs"] == pytest.approx(4.5 * s)
    assert out["rmse"] == pytest.approx(s * math.sqrt((89 + 74) / 6))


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
