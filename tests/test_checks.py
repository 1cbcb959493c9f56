"""Bad input at the public boundary: clear errors naming the argument (docs/spec.md
section 6)."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo

from .helpers import random_rig_grid

T = 50
I64 = torch.int64


@pytest.fixture
def pts():
    return torch.randn(T, 3)


@pytest.fixture
def img():
    return torch.randint(0, 3, (T,))


@pytest.mark.parametrize(
    ("kwargs", "exc", "words"),
    [
        ({"points": torch.randn(T, 2)}, ValueError, "points: expected shape (T, 3)"),
        ({"points": torch.randn(T)}, ValueError, "points: expected shape (T, 3)"),
        ({"points": torch.randint(0, 5, (T, 3))}, TypeError, "points: expected a floating"),
        ({"points": [[0.0, 1.0, 2.0]]}, TypeError, "points: expected a torch.Tensor"),
        ({"image_id": torch.zeros(T - 1, dtype=I64)}, ValueError, "image_id: expected shape (50,"),
        ({"image_id": torch.zeros(T)}, TypeError, "image_id: expected an integer dtype"),
        ({"image_id": -torch.ones(T, dtype=I64)}, ValueError, "image_id: expected values >="),
        ({"frame_id": torch.zeros(T, 1, dtype=I64)}, ValueError, "frame_id: expected shape"),
        ({"frame_id": torch.full((T,), -2)}, ValueError, "frame_id: expected values >= 0"),
        ({"frame_id": torch.full((T,), 3), "n_frames": 2}, ValueError, "values < n_frames"),
        ({"valid": torch.ones(T)}, TypeError, "valid: expected dtype torch.bool"),
        ({"valid": torch.ones(T + 1, dtype=torch.bool)}, ValueError, "valid: expected shape"),
        ({"window": 4}, ValueError, "window: expected an odd int"),
        ({"window": 0}, ValueError, "window: expected an int >= 1"),
        ({"window": 3.0}, TypeError, "window: expected an int"),
        ({"n_theta": 0}, ValueError, "n_theta: expected an int >= 1"),
        ({"n_h": -1}, ValueError, "n_h: expected an int >= 1"),
        ({"n_h": True}, TypeError, "n_h: expected an int"),
        ({"n_frames": 0}, ValueError, "n_frames: expected an int >= 1"),
        ({"h_range": torch.zeros(3)}, ValueError, "h_range: expected shape"),
        ({"h_range": torch.zeros(2, dtype=torch.int64)}, TypeError, "h_range: expected a floating"),
        ({"backend": "tpu"}, ValueError, "backend: expected one of"),
        ({"image_id": None}, ValueError, "image_id: expected a (T,) tensor"),
        ({"exclude_same_image": 1}, TypeError, "exclude_same_image: expected a bool"),
    ],
)
def test_build_grid_rejects(pts, img, kwargs, exc, words):
    args = {"points": pts, "image_id": img, **kwargs}
    with pytest.raises(exc) as info:
        cdo.build_grid(args.pop("points"), args.pop("image_id"), **args)
    assert words in str(info.value)


def test_point_maps_reject_explicit_ids():
    maps = torch.randn(1, 2, 3, 4, 3)
    with pytest.raises(ValueError, match="image_id, frame_id: expected None"):
        cdo.build_grid(maps, torch.zeros(24, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"valid: expected shape \(1, 2, 3, 4\)"):
        cdo.build_grid(maps, valid=torch.ones(24, dtype=torch.bool))


def test_bad_points_values_are_not_errors():
    pts = torch.tensor([[float("nan"), 0, 0], [float("inf"), 1, 1], [0, 0, 5.0], [1.0, 0, 0]])
    grid = cdo.build_grid(pts, torch.tensor([0, 1, 2, 3]))
    assert grid.cell[:3].tolist() == [-1, -1, -1] and grid.cell[3] >= 0


def test_bucket_sort_rejects():
    with pytest.raises(ValueError, match=r"cell: expected values in \[-1, 4\)"):
        cdo.bucket_sort(torch.tensor([0, 4]), 4)
    with pytest.raises(ValueError, match=r"cell: expected values in \[-1, 4\)"):
        cdo.bucket_sort(torch.tensor([-2, 0]), 4)
    with pytest.raises(TypeError, match="cell: expected an integer dtype"):
        cdo.bucket_sort(torch.zeros(3), 4)
    with pytest.raises(ValueError, match=r"cell: expected shape \(T,\)"):
        cdo.bucket_sort(torch.zeros(3, 1, dtype=torch.int64), 4)
    with pytest.raises(ValueError, match="n_cells: expected an int >= 1"):
        cdo.bucket_sort(torch.zeros(3, dtype=torch.int64), 0)


def test_mixed_devices_are_rejected(pts, img):
    meta_ids = torch.zeros(T, dtype=torch.int64, device="meta")
    with pytest.raises(ValueError, match="image_id: expected a tensor on cpu"):
        cdo.build_grid(pts, meta_ids)
    with pytest.raises(ValueError, match="valid: expected a tensor on cpu"):
        cdo.build_grid(pts, img, valid=torch.ones(T, dtype=torch.bool, device="meta"))


def test_attention_rejects():
    grid = random_rig_grid(40, 3, 0)
    q = torch.randn(40, 2, 4)
    with pytest.raises(ValueError, match=r"q: expected shape \(T, H, C\)"):
        cdo.windowed_attention(q[:, 0], q, q, grid)
    with pytest.raises(ValueError, match="q: expected T = 40 tokens"):
        cdo.windowed_attention(q[:30], q[:30], q[:30], grid)
    with pytest.raises(ValueError, match="k, v: expected the shape of q"):
        cdo.windowed_attention(q, q[:, :1], q, grid)
    with pytest.raises(TypeError, match="q, k, v: expected one dtype"):
        cdo.windowed_attention(q, q.double(), q, grid)
    with pytest.raises(TypeError, match="supports dtypes"):
        cdo.windowed_attention(q.int(), q.int(), q.int(), grid)
    with pytest.raises(TypeError, match="grid: expected a CylinderGrid"):
        cdo.windowed_attention(q, q, q, object())
    with pytest.raises(ValueError, match="k: expected a tensor on cpu"):
        cdo.windowed_attention(q, q.to("meta"), q, grid)
    with pytest.raises(TypeError, match="scale: expected a finite float"):
        cdo.windowed_attention(q, q, q, grid, scale=float("nan"))


def test_missing_backend_says_why():
    grid = random_rig_grid(40, 3, 0)
    q = torch.randn(40, 2, 4)
    reason = cdo.backend_unavailable_reason("cuda", torch.device("cpu"))
    assert reason
    with pytest.raises(RuntimeError, match="backend 'cuda' is not available on cpu"):
        cdo.windowed_attention(q, q, q, grid, backend="cuda")


def test_a_named_backend_refuses_what_it_does_not_support():
    """auto falls through (tests/test_registry.py); a named backend says why it cannot."""
    if cdo.backend_unavailable_reason("warp", torch.device("cpu")) is not None:
        pytest.skip("the warp backend is not available")
    grid = random_rig_grid(40, 3, 0)
    q = torch.randn(40, 2, 4, dtype=torch.bfloat16)
    with pytest.raises(TypeError, match="q: the 'warp' backend supports dtypes"):
        cdo.windowed_attention(q, q, q, grid, backend="warp")
