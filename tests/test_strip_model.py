"""A model of the tiled kernels' strips of cells (csrc/cuda/tile.cuh: tiled_strip_cells,
strip_of, strip_rows, in_strip_window), checked on the CPU against the reference candidate
lists.

A block takes S consecutive cells of one grid row; the queries of the strip see one window,
the union of their cells' windows (columns a = u0 - r .. u0 + S - 1 + r), and each pair is
kept when the key's column x in strip coordinates ((u - a) mod n_theta) and the query's cell
i in the strip satisfy 0 <= x - i < len1 (len1 the columns of one cell's window), and the
cameras differ. This is exact only while the strip's window does not meet itself around the
cylinder (S + 2r <= n_theta, which the layout enforces): the model must give every valid
token exactly the reference's candidates, each once, on random grids of every shape.
"""

from __future__ import annotations

import random

import pytest
import torch

import crossdepth_ops as cdo

from .helpers import grid_from_cells


def strip_cells(n_tokens: int, n_cells: int, n_theta: int, r: int, forced: int | None) -> int:
    """tile::tiled_strip_cells: 8, 4 or 2 while T S <= 8 n_cells (else 1), or ``forced``;
    then at most n_theta - 2r (1 at least)."""
    strip = 1
    if forced is not None:
        strip = forced
    else:
        for s in (8, 4, 2):
            if n_tokens * s <= 8 * n_cells:
                strip = s
                break
    while strip > 1 and strip + 2 * r > n_theta:
        strip -= 1
    return strip


def window_rows(cell: int, n_theta: int, n_h: int, r: int) -> tuple[int, int, int, int]:
    """common.cuh window_rows: (first_row, n_rows, a, len) of a cell's window."""
    fv, u = divmod(cell, n_theta)
    f, v = divmod(fv, n_h)
    d_hi = min(r, n_theta - r - 1)
    v_lo, v_hi = max(v - r, 0), min(v + r, n_h - 1)
    return (f * n_h + v_lo) * n_theta, v_hi - v_lo + 1, (u - r) % n_theta, d_hi + r + 1


def strip_candidates(grid, strip: int) -> dict[int, list[int]]:
    """Token -> its candidates as the strip kernels visit them (sorted positions walked range
    by range, the column and camera tests per pair)."""
    n_theta, n_h, r = grid.n_theta, grid.n_h, (grid.window - 1) // 2
    offsets, order = grid.offsets.tolist(), grid.order.tolist()
    cell, image = grid.cell.tolist(), grid.image_id.tolist()
    strips_per_row = -(-n_theta // strip)
    n_strips = grid.n_cells // n_theta * strips_per_row
    seen: dict[int, list[int]] = {}
    for b in range(n_strips):
        row, j = divmod(b, strips_per_row)
        u0 = j * strip
        n = min(strip, n_theta - u0)
        c0 = row * n_theta + u0
        qb, qe = offsets[c0], offsets[c0 + n]
        if qb == qe:
            continue
        first_row, n_rows, a, len1 = window_rows(c0, n_theta, n_h, r)  # len1: one cell's
        length = len1 + n - 1  # the strip's columns
        assert length <= n_theta, "a strip's window met itself around the cylinder"
        wraps = a + length > n_theta
        keys: list[int] = []
        for i in range(n_rows):
            base = first_row + i * n_theta
            keys += range(offsets[base + a], offsets[base + (n_theta if wraps else a + length)])
            if wraps:
                keys += range(offsets[base], offsets[base + a + length - n_theta])
        assert len(keys) == len(set(keys)), "a window position staged twice"
        for p in range(qb, qe):
            t = order[p]
            assert t not in seen, "a token in two strips"
            i_q = cell[t] - c0
            assert 0 <= i_q < n
            cands = []
            for pk in keys:
                s = order[pk]
                x = (cell[s] % n_theta - a) % n_theta
                if 0 <= x - i_q < len1 and not (grid.exclude_same_image and image[s] == image[t]):
                    cands.append(s)
            seen[t] = cands
    return seen


def _random_case(rng: random.Random):
    n_theta = rng.choice([1, 2, 3, 4, 5, 7, 9, 12, 13, 16, 40])
    n_h = rng.choice([1, 2, 3, 5])
    window = rng.choice([1, 3, 5, 7])
    n_frames = rng.choice([1, 1, 2])
    n_cells = n_frames * n_h * n_theta
    n = rng.randint(0, min(300, 6 * n_cells))
    cell = [rng.randrange(n_cells) if rng.random() > 0.1 else -1 for _ in range(n)]
    image = [rng.randrange(3) for _ in range(n)]
    exclude = rng.random() < 0.8
    forced = rng.choice([None, None, 1, 2, 3, 4, 8, 16])
    grid = grid_from_cells(cell, image, n_theta=n_theta, n_h=n_h, window=window,
                           n_frames=n_frames, exclude_same_image=exclude)
    strip = strip_cells(n, n_cells, n_theta, (window - 1) // 2, forced)
    return grid, strip


@pytest.mark.parametrize("seed", range(8))
def test_strip_model_gives_the_reference_candidates(seed):
    """On 40 random grids per seed (wrapping rows, n_theta <= 2r, short last strips, several
    frames, empty cells, invalid tokens), every valid token gets exactly the reference's
    candidate set, each candidate once."""
    rng = random.Random(seed)
    for _ in range(40):
        grid, strip = _random_case(rng)
        nbr_off, nbr_idx = cdo.window_neighbors(grid, backend="torch")
        got = strip_candidates(grid, strip)
        valid = [t for t, c in enumerate(grid.cell.tolist()) if c >= 0]
        assert sorted(got) == valid, "not every valid token is a query of exactly one strip"
        for t in valid:
            ref = nbr_idx[nbr_off[t]:nbr_off[t + 1]].tolist()
            assert len(got[t]) == len(set(got[t])), "a candidate visited twice"
            assert sorted(got[t]) == sorted(ref), (
                f"token {t}: strip {strip}, n_theta {grid.n_theta}, window {grid.window}"
            )


def test_strip_model_needs_the_clamp():
    """Without the clamp (S + 2r > n_theta) the column test is not exact: the model finds a
    grid where the strip's window meets itself, so the clamp in tiled_strip_cells matters."""
    cell = torch.arange(6)  # one token in each cell of a 6-column row
    grid = grid_from_cells(cell, torch.arange(6) % 2, n_theta=6, n_h=1, window=5)
    with pytest.raises(AssertionError, match="met itself"):
        strip_candidates(grid, 4)  # 4 + 2 * 2 > 6
    assert strip_cells(6, 6, 6, 2, 4) == 2
    assert strip_candidates(grid, 2)  # clamped: exact (the random test covers the rest)
