"""cylinder_bin: hand-worked cells, h ranges, invalid tokens, frames (docs/spec.md section 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.rigs import make_rig

NAN = float("nan")
INF = float("inf")

# A token may land on either side of a bin edge only this close to it (relative to the
# coordinate): docs/spec.md's 1e-5 covers float32 atan2 differing by an ulp between
# libraries; float64 ulps are 2^29 times finer, and a float32 constant (pi rounded to float32
# moves u by 5e-6 of a bin at n_theta = 360) must not hide inside the allowance.
EDGE_TOL = {torch.float32: 1e-5, torch.float64: 1e-12}


def _near_edge(x: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """Where a continuous grid coordinate lies within EDGE_TOL (relative) of an integer."""
    return np.abs(x - np.round(x)) <= EDGE_TOL[dtype] * np.maximum(np.abs(x), 1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tokens_just_either_side_of_every_edge(cpu_backend, dtype):
    """Tokens delta of a bin from every column edge (wrap included) and every row edge:
    float64 resolves delta = 1e-6 bin, where a float32 pi would already move u by 5e-6."""
    n_theta, n_h = 360, 128
    delta = 1e-6 if dtype == torch.float64 else 1e-3
    k = torch.arange(n_theta, dtype=torch.float64).repeat_interleave(2)
    side = torch.tensor([-1.0, 1.0], dtype=torch.float64).repeat(n_theta)
    theta = (k + side * delta) * (2 * math.pi / n_theta) - math.pi
    # Rows: rho = 1 and a fixed h range [0, 1], so h = z and v_cont = 128 z.
    j = torch.arange(1, n_h, dtype=torch.float64).repeat_interleave(2)
    side_v = torch.tensor([-1.0, 1.0], dtype=torch.float64).repeat(n_h - 1)
    z = torch.cat([torch.full_like(theta, 0.5 / n_h), (j + side_v * delta) / n_h])
    theta = torch.cat([theta, torch.full_like(j, 0.5 * 2 * math.pi / n_theta - math.pi)])
    pts = torch.stack([torch.cos(theta), torch.sin(theta), z], dim=1).to(dtype)
    cell, _ = cdo.cylinder_bin(
        pts, n_theta=n_theta, n_h=n_h, h_range=torch.tensor([0.0, 1.0]), backend=cpu_backend
    )
    m = 2 * n_theta
    want_u = torch.remainder(k.long() - (side < 0).long(), n_theta)
    assert torch.equal(cell[:m] % n_theta, want_u)
    assert (cell[:m] // n_theta == 0).all()
    assert (cell[m:] % n_theta == 0).all()
    assert torch.equal(cell[m:] // n_theta, j.long() - (side_v < 0).long())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_theta_bins_and_wrap(cpu_backend, dtype):
    # n_theta = 4: u = floor((theta + pi) * 2 / pi) mod 4.
    pts = torch.tensor(
        [
            [1.0, 0.0, 0.0],  # theta 0 -> 2.0 -> u 2
            [1.0, 1.0, 0.0],  # pi/4 -> 2.5 -> 2
            [-1.0, -1.0, 0.0],  # -3pi/4 -> 0.5 -> 0
            [-1.0, 1.0, 0.0],  # 3pi/4 -> 3.5 -> 3
            [-1.0, 0.0, 0.0],  # +pi -> 4.0 -> wraps to 0
            [-1.0, -0.0, 0.0],  # -pi -> 0.0 -> 0
            [1.0, -1.0, 0.0],  # -pi/4 -> 1.5 -> 1
        ],
        dtype=dtype,
    )
    cell, h_range = cdo.cylinder_bin(pts, n_theta=4, n_h=1, backend=cpu_backend)
    assert cell.tolist() == [2, 2, 0, 3, 0, 0, 1]
    assert cell.dtype == torch.int64
    assert h_range.tolist() == [[0.0, 0.0]]


def test_height_bins_clamp_and_range(cpu_backend):
    # rho = 1, so h = z; h range [0, 2]; n_h = 4: v = floor(h / 2 * 4) clamped.
    pts = torch.tensor([[1.0, 0, 0.0], [0, 1.0, 0.3], [0, -1.0, 1.0], [-0.6, 0.8, 2.0]])
    cell, h_range = cdo.cylinder_bin(pts, n_theta=4, n_h=4, backend=cpu_backend)
    assert h_range.tolist() == [[0.0, 2.0]]
    v = (cell // 4).tolist()
    assert v == [0, 0, 2, 3]  # 0.3 -> 0.6 -> 0; 1 -> 2; 2 -> 4 -> clamped to 3


def test_h_is_z_over_rho(cpu_backend):
    pts = torch.tensor([[3.0, 4.0, 5.0], [6.0, 8.0, 0.0], [0.0, 2.0, -4.0]], dtype=torch.float64)
    _, h_range = cdo.cylinder_bin(pts, n_theta=8, n_h=2, backend=cpu_backend)
    assert h_range.tolist() == [[-2.0, 1.0]]


def test_degenerate_h_range_gives_row_zero(cpu_backend):
    pts = torch.tensor([[1.0, 0.0, 0.5], [0.0, 2.0, 1.0], [-3.0, 0.0, 1.5]])
    cell, h_range = cdo.cylinder_bin(pts, n_theta=4, n_h=8, backend=cpu_backend)
    assert torch.equal(h_range, torch.tensor([[0.5, 0.5]]))
    assert (cell // 4).tolist() == [0, 0, 0]


def test_invalid_tokens_get_minus_one_and_leave_the_range(cpu_backend):
    pts = torch.tensor(
        [
            [1.0, 0.0, 0.0],
            [NAN, 0.0, 0.0],
            [1.0, INF, 0.0],
            [0.0, 0.0, 1.0],  # rho = 0
            [1e-7, 0.0, 5.0],  # rho <= 1e-6
            [1.0, 0.0, 100.0],  # masked out by valid
            [0.0, 1.0, 1.0],
        ]
    )
    valid = torch.tensor([True, True, True, True, True, False, True])
    cell, h_range = cdo.cylinder_bin(pts, valid=valid, n_theta=4, n_h=2, backend=cpu_backend)
    assert cell.tolist()[1:6] == [-1] * 5
    assert h_range.tolist() == [[0.0, 1.0]]
    assert cell[0] == 2 and cell[6] == 1 * 4 + 3


def test_two_frames_have_their_own_range_and_offset(cpu_backend):
    pts = torch.tensor([[1.0, 0, 0.0], [1.0, 0, 1.0], [1.0, 0, -4.0], [1.0, 0, 4.0]])
    frame = torch.tensor([0, 0, 1, 1])
    cell, h_range = cdo.cylinder_bin(pts, frame_id=frame, n_theta=4, n_h=2, backend=cpu_backend)
    assert h_range.tolist() == [[0.0, 1.0], [-4.0, 4.0]]
    plane = 2 * 4
    assert cell.tolist() == [2, 1 * 4 + 2, plane + 2, plane + 4 + 2]


def test_frame_without_valid_tokens_reports_zero_range(cpu_backend):
    pts = torch.tensor([[1.0, 0, 0.0], [1.0, 0, 1.0], [NAN, 0, 0.0]])
    frame = torch.tensor([0, 0, 2])
    cell, h_range = cdo.cylinder_bin(
        pts, frame_id=frame, n_frames=3, n_theta=4, n_h=2, backend=cpu_backend
    )
    assert h_range.tolist() == [[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]
    assert cell[2] == -1


def test_fixed_h_range_broadcasts_and_clamps(cpu_backend):
    pts = torch.tensor([[1.0, 0, -10.0], [1.0, 0, 0.5], [1.0, 0, 10.0]])
    cell, h_range = cdo.cylinder_bin(
        pts, n_theta=4, n_h=4, h_range=torch.tensor([0.0, 1.0]), backend=cpu_backend
    )
    assert h_range.tolist() == [[0.0, 1.0]]
    assert (cell // 4).tolist() == [0, 2, 3]


def test_half_points_are_binned_in_float32(cpu_backend):
    pts = torch.tensor([[1.0, 1.0, 0.0], [-1.0, 1.0, 1.0]], dtype=torch.float16)
    cell, h_range = cdo.cylinder_bin(pts, n_theta=4, n_h=2, backend=cpu_backend)
    assert h_range.dtype == torch.float32
    ref, _ = cdo.cylinder_bin(pts.float(), n_theta=4, n_h=2, backend="torch")
    assert torch.equal(cell, ref)


def _formula_cells(
    pts: torch.Tensor, frame_id: torch.Tensor, n_frames: int, n_theta: int, n_h: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """docs/spec.md section 1 in numpy float64 (every token valid): cells, the per-frame h
    range, and where a token lies so close to a bin edge that either side is allowed."""
    p = pts.double().numpy()
    f = frame_id.numpy()
    theta = np.arctan2(p[:, 1], p[:, 0])
    h = p[:, 2] / np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
    h_range = np.array([[h[f == b].min(), h[f == b].max()] for b in range(n_frames)])
    lo, hi = h_range[f, 0], h_range[f, 1]
    u_cont = (theta + np.pi) * (n_theta / (2 * np.pi))
    v_cont = (h - lo) / (hi - lo) * n_h
    u = np.floor(u_cont).astype(np.int64) % n_theta
    v = np.clip(np.floor(v_cont).astype(np.int64), 0, n_h - 1)
    near = _near_edge(u_cont, pts.dtype) | _near_edge(v_cont, pts.dtype)
    return (f * n_h + v) * n_theta + u, h_range, near


def test_matches_formula_on_random_points(cpu_backend):
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(5000, 3, generator=g, dtype=torch.float64) * 7
    n_theta, n_h = 360, 128
    cell, h_range = cdo.cylinder_bin(pts, n_theta=n_theta, n_h=n_h, backend=cpu_backend)
    expect, want_range, near = _formula_cells(
        pts, torch.zeros(5000, dtype=torch.int64), 1, n_theta, n_h
    )
    assert np.array_equal(h_range.numpy(), want_range)
    assert np.array_equal(cell.numpy()[~near], expect[~near])
    assert (cell >= 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_yawed_rig_matches_formula(cpu_backend, dtype):
    """Two 2x frames of the rig turned by 45 degrees, whose theta = +-pi seam lies inside the
    overlap of two cameras: every token's cell as the formula gives it."""
    rig = make_rig("2x", 2, seed=0, yaw_offset_deg=45.0)
    points, image_id, frame_id = rig.packed()
    pts = points.to(dtype)
    n_theta, n_h = 360, 128
    cell, h_range = cdo.cylinder_bin(
        pts, frame_id=frame_id, n_frames=2, n_theta=n_theta, n_h=n_h, backend=cpu_backend
    )
    expect, want_range, near = _formula_cells(pts, frame_id, 2, n_theta, n_h)
    np.testing.assert_allclose(h_range.double().numpy(), want_range, rtol=EDGE_TOL[dtype])
    assert near.mean() < 0.01  # the allowance forgives few tokens (none in float64)
    assert np.array_equal(cell.numpy()[~near], expect[~near])
    # Both sides of the seam hold tokens of two cameras.
    u = cell % n_theta
    for col in (0, n_theta - 1):
        assert image_id[u == col].unique().numel() >= 2


def test_deterministic(cpu_backend):
    pts = torch.randn(3000, 3) * 5
    frame = torch.randint(0, 3, (3000,))
    a = cdo.cylinder_bin(pts, frame_id=frame, backend=cpu_backend)
    b = cdo.cylinder_bin(pts, frame_id=frame, backend=cpu_backend)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_empty_input(cpu_backend):
    cell, h_range = cdo.cylinder_bin(torch.zeros(0, 3), backend=cpu_backend)
    assert cell.shape == (0,) and h_range.tolist() == [[0.0, 0.0]]


def extreme_h_cases() -> list[tuple[torch.Tensor, torch.Tensor | None, list[int]]]:
    """(points, fixed h_range or None, expected v per token) where h or the arithmetic
    leaves the finite range: every valid token still gets a cell on the grid."""
    f32, f64 = torch.float32, torch.float64
    return [
        # h = 3e38 / 1e-5 overflows float32 to +inf: span = inf, v = (h - h_min) / inf is 0
        # for finite h and NaN for the infinite one, which lands in row 0.
        (
            torch.tensor([[1e-5, 0.0, 3e38], [1.0, 0.0, 0.5], [0.0, 1.0, -0.5]], dtype=f32),
            None,
            [0, 0, 0],
        ),
        # A given range far below/above the tokens: v overflows int64 before the clamp.
        (
            torch.tensor([[1.0, 0.0, 1e10], [1.0, 0.0, -1e10], [1.0, 0.0, 3e-12]], dtype=f64),
            torch.tensor([0.0, 1e-11], dtype=f64),
            [7, 0, 2],
        ),
        # A NaN in a given range: no comparison holds, the tokens land in row 0.
        (
            torch.tensor([[1.0, 0.0, 0.3], [0.0, 1.0, 0.7]], dtype=f64),
            torch.tensor([NAN, 1.0], dtype=f64),
            [0, 0],
        ),
    ]


@pytest.mark.parametrize("case", range(3))
def test_extreme_h_stays_on_the_grid(cpu_backend, case):
    pts, h_range, expected_v = extreme_h_cases()[case]
    cell, _ = cdo.cylinder_bin(pts, n_theta=4, n_h=8, h_range=h_range, backend=cpu_backend)
    assert ((cell >= 0) & (cell < 4 * 8)).all(), cell
    assert (cell // 4).tolist() == expected_v


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reference_sqrt_is_correctly_rounded(dtype):
    """The reference's rho uses an IEEE (correctly rounded) square root, as the Warp and CUDA
    kernels do: torch.sqrt on the CPU goes through MKL, which is not correctly rounded on
    every CPU (1 ulp off for sqrt(1 - 2^-24) in float32 on AMD EPYC). numpy's sqrt is IEEE."""
    import numpy as np

    from crossdepth_ops.backends.torch_ref.cylinder_bin import sqrt_rn

    info = torch.finfo(dtype)
    one = torch.ones((), dtype=dtype)
    special = torch.tensor(
        [
            0.0,
            -0.0,
            1.0,
            4.0,
            math.inf,
            -1.0,
            math.nan,
            info.tiny,
            info.tiny / 8,
            info.max,
            info.eps,
            2.0**-60,
            2.0**60,
        ],
        dtype=dtype,
    )
    near_one = torch.cat(
        [torch.nextafter(one, one * 2).reshape(1), torch.nextafter(one, one * 0).reshape(1)]
    )
    g = torch.Generator().manual_seed(0)
    # sums of two squares (rho^2 of the binning) and values spread over the whole exponent
    # range, subnormals included (float64: the rescaled branches below 2^-900 and above 2^900)
    xy = torch.randn(2, 200_000, generator=g, dtype=torch.float64).to(dtype)
    lo, hi = math.log2(info.tiny) - 20, math.log2(info.max) - 0.5
    spread = torch.exp2(torch.empty(100_000, dtype=torch.float64).uniform_(lo, hi, generator=g))
    a = torch.cat([special, near_one, xy[0] * xy[0] + xy[1] * xy[1], spread.to(dtype)])
    got = sqrt_rn(a).numpy()
    with np.errstate(invalid="ignore"):
        want = np.sqrt(a.numpy())
    nan = np.isnan(want)
    assert nan.sum() == 2 and np.array_equal(np.isnan(got), nan)  # sqrt(-1), sqrt(NaN)
    bits = np.uint32 if dtype == torch.float32 else np.uint64
    wrong = np.flatnonzero(got[~nan].view(bits) != want[~nan].view(bits))
    assert wrong.size == 0, f"{wrong.size} roots not correctly rounded: {a[~nan][wrong[:3]]}"
