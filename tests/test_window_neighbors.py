"""window_neighbors: wrap, clipped rows, de-duplication, exclusion, symmetry (docs/spec.md 3)."""

from __future__ import annotations

import pytest
import torch

import crossdepth_ops as cdo
from crossdepth_ops.rigs import make_rig

from .helpers import (
    SHAPE_FAMILIES,
    brute_candidates,
    dense_cell_grid,
    grid_from_cells,
    grid_oracle,
    lists_to_csr,
    random_rig_grid,
    seam_crossing_pairs,
    shape_family_grid,
)


def _lists(grid, backend):
    nbr_offsets, nbr_index = cdo.window_neighbors(grid, backend=backend)
    assert nbr_offsets.dtype == nbr_index.dtype == torch.int64
    assert nbr_offsets.shape == (grid.n_tokens + 1,)
    return [nbr_index[a:b].tolist() for a, b in zip(nbr_offsets[:-1], nbr_offsets[1:])]


def _cell(v, u, n_theta=8):
    return v * n_theta + u


# n_theta = 8, n_h = 3, window 3 (r = 1). Tokens: A (1, 0) img 0, B (1, 7) img 1,
# C (0, 1) img 1, D (2, 2) img 1, E (1, 0) img 0, F invalid.
CELLS = [_cell(1, 0), _cell(1, 7), _cell(0, 1), _cell(2, 2), _cell(1, 0), -1]
IMAGES = [0, 1, 1, 1, 0, 0]


def test_hand_worked_wrap_and_exclusion(cpu_backend):
    grid = grid_from_cells(CELLS, IMAGES, n_theta=8, n_h=3, window=3, backend=cpu_backend)
    lists = _lists(grid, cpu_backend)
    # A: row 0 -> u' 7, 0, 1: C; row 1 -> u' 7: B, u' 0: A, E (same image); row 2: none.
    assert lists[0] == [2, 1]
    assert lists[4] == [2, 1]
    # B (1, 7): row 0 -> u' 6, 7, 0: none (C at u 1); row 1 -> u' 0: A, E; row 2: none.
    assert lists[1] == [0, 4]
    # C (0, 1): row 0 is the top row (v' = -1 clipped); row 1 -> u' 0: A, E.
    assert lists[2] == [0, 4]
    # D (2, 2): row 1 -> u' 1, 2, 3: none; row 2: only D itself (same image).
    assert lists[3] == []
    assert lists[5] == []


def test_hand_worked_without_exclusion(cpu_backend):
    grid = grid_from_cells(
        CELLS, IMAGES, n_theta=8, n_h=3, window=3, exclude_same_image=False, backend=cpu_backend
    )
    lists = _lists(grid, cpu_backend)
    assert lists[0] == [2, 1, 0, 4]  # row 0: C; row 1: u' 7: B, u' 0: A, E
    assert lists[3] == [3]  # D sees itself
    assert lists[5] == []


def test_small_n_theta_visits_each_cell_once(cpu_backend):
    # n_theta = 3 with window 5: offsets -2..2 reach every column, each counted once.
    cells = [0, 1, 2, 1]
    grid = grid_from_cells(cells, [0, 1, 2, 3], n_theta=3, n_h=1, window=5, backend=cpu_backend)
    lists = _lists(grid, cpu_backend)
    # token 0 (u 0): d = -2 -> u' 1 (tokens 1, 3), d = -1 -> u' 2 (token 2), d = 0 -> u' 0.
    assert lists[0] == [1, 3, 2]
    # token 1 (u 1): d = -2 -> u' 2, d = -1 -> u' 0, d = 0 -> u' 1 (token 3).
    assert lists[1] == [2, 0, 3]
    assert all(len(set(x)) == len(x) for x in lists)


def test_single_row_and_frames_do_not_mix(cpu_backend):
    n_theta, n_h = 6, 1
    plane = n_h * n_theta
    cells = [0, 1, plane + 0, plane + 1]
    grid = grid_from_cells(
        cells, [0, 1, 0, 1], n_theta=n_theta, n_h=n_h, window=3, n_frames=2, backend=cpu_backend
    )
    assert _lists(grid, cpu_backend) == [[1], [0], [3], [2]]


def test_all_tokens_in_one_cell(cpu_backend):
    n = 40
    grid = grid_from_cells(
        [5] * n, [i % 2 for i in range(n)], n_theta=10, n_h=2, window=5, backend=cpu_backend
    )
    lists = _lists(grid, cpu_backend)
    assert lists[0] == list(range(1, n, 2))
    assert lists[1] == list(range(0, n, 2))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("window", [1, 3, 5])
def test_random_rigs_match_brute_force(cpu_backend, seed, window):
    grid = random_rig_grid(
        300, 4, seed, n_theta=12, n_h=5, window=window, n_frames=2, backend=cpu_backend
    )
    assert _lists(grid, cpu_backend) == brute_candidates(grid)


@pytest.mark.parametrize("exclude", [True, False])
def test_symmetry(cpu_backend, exclude):
    grid = random_rig_grid(
        800, 6, 5, n_theta=20, n_h=6, exclude_same_image=exclude, backend=cpu_backend
    )
    lists = _lists(grid, cpu_backend)
    pairs = {(t, s) for t, c in enumerate(lists) for s in c}
    assert pairs, "the rig must have candidates for the test to mean anything"
    assert pairs == {(s, t) for t, s in pairs}


def test_deterministic(cpu_backend):
    grid = random_rig_grid(500, 3, 9, backend=cpu_backend)
    a = cdo.window_neighbors(grid, backend=cpu_backend)
    b = cdo.window_neighbors(grid, backend=cpu_backend)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize(("n_theta", "n_h", "window"), [(8, 3, 3), (360, 128, 5), (2, 1, 5)])
def test_zero_tokens(cpu_backend, n_theta, n_h, window):
    """A grid without tokens has empty lists (the reference once failed to reshape them), and
    the attention over it returns empty outputs and gradients."""
    empty = torch.zeros(0, dtype=torch.int64)
    grid = grid_from_cells(
        empty, empty, n_theta=n_theta, n_h=n_h, window=window, backend=cpu_backend
    )
    nbr_off, nbr_idx = cdo.window_neighbors(grid, backend=cpu_backend)
    assert nbr_off.tolist() == [0] and nbr_idx.numel() == 0
    q = torch.zeros(0, 2, 4, requires_grad=True)
    out, lse = cdo.windowed_attention(q, q, q, grid, return_lse=True, backend=cpu_backend)
    assert out.shape == (0, 2, 4) and lse.shape == (0, 2)
    (grad,) = torch.autograd.grad(out.sum(), q, allow_unused=True)
    assert grad is None or grad.shape == (0, 2, 4)


@pytest.mark.parametrize("exclude", [True, False])
@pytest.mark.parametrize("family", list(SHAPE_FAMILIES))
def test_shape_families_match_brute_force(cpu_backend, family, exclude):
    """Every shape family the fast backends are tested on (windows 7-31, one column, one row,
    several frames, n_theta <= 2r, exclusion off), against the pair-by-pair brute force."""
    grid = shape_family_grid(family, exclude_same_image=exclude, backend=cpu_backend)
    brute = brute_candidates(grid)
    assert sum(map(len, brute)) > 0
    assert _lists(grid, cpu_backend) == brute


@pytest.mark.parametrize("exclude", [True, False])
@pytest.mark.parametrize("family", list(SHAPE_FAMILIES))
def test_cell_oracle_matches_brute_force(family, exclude):
    """The cell-by-cell oracle that the rig tests use states the same relation."""
    n, n_theta, n_h, window, n_frames = SHAPE_FAMILIES[family]
    grid = dense_cell_grid(n, n_theta, n_h, window, n_frames, seed=n, exclude_same_image=exclude)
    assert grid_oracle(grid) == brute_candidates(grid)


@pytest.fixture(scope="module")
def yawed_rig_tokens() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Packed tokens of two 2x frames of the rig turned by 45 degrees (seam in an overlap)."""
    return make_rig("2x", 2, seed=0, yaw_offset_deg=45.0).packed()


@pytest.mark.parametrize("exclude", [True, False])
def test_yawed_rig_matches_cell_oracle(cpu_backend, yawed_rig_tokens, exclude):
    """A rig whose theta = +-pi seam falls inside a camera overlap: thousands of candidate
    pairs wrap around the cylinder, and every backend's lists equal the oracle's."""
    points, image_id, frame_id = yawed_rig_tokens
    grid = cdo.build_grid(
        points,
        image_id,
        frame_id=frame_id,
        n_frames=2,
        exclude_same_image=exclude,
        backend=cpu_backend,
    )
    assert seam_crossing_pairs(grid) >= 4_000
    want = lists_to_csr(grid_oracle(grid))
    got = cdo.window_neighbors(grid, backend=cpu_backend)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
