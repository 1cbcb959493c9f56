"""scripts/block_cost_model.py: its prefix-sum block costs against a direct count."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

_PATH = Path(__file__).resolve().parents[1] / "scripts" / "block_cost_model.py"
_spec = importlib.util.spec_from_file_location("block_cost_model", _PATH)
model = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(model)


def _direct(occ: torch.Tensor, s: int, rows: int, r: int) -> dict[str, float]:
    """The same costs by looping over every block's cells (theta wraps, h does not)."""
    n_h, n_theta = occ.shape
    blocks, staged, tiles, work = 0, 0, 0, 0
    for h0 in range(0, n_h, rows):
        for t0 in range(0, n_theta, s):
            cells = [(h, t) for h in range(h0, min(n_h, h0 + rows))
                     for t in range(t0, min(n_theta, t0 + s))]
            q = sum(int(occ[h, t]) for h, t in cells)
            if q == 0:
                continue
            keys = sum(int(occ[h, t % n_theta])
                       for h in range(max(0, h0 - r), min(n_h, h0 + rows + r))
                       for t in range(t0 - r, min(n_theta, t0 + s) + r))
            blocks += 1
            staged += keys
            tiles += math.ceil(q / model.ROWS)
            work += math.ceil(q / model.ROWS) * math.ceil(keys / model.CHUNK)
    t = int(occ.sum())
    return {"blocks": blocks, "staged_per_token": staged / t, "fill": t / (model.ROWS * tiles),
            "tile_chunks": work}


@pytest.mark.parametrize("s, rows, r", [(1, 1, 2), (4, 1, 2), (3, 2, 1), (8, 4, 2), (5, 3, 0)])
def test_block_costs_match_a_direct_count(s: int, rows: int, r: int) -> None:
    gen = torch.Generator().manual_seed(s * 100 + rows * 10 + r)
    occ = torch.randint(0, 40, (9, 22), generator=gen)
    occ[occ < 25] = 0  # empty cells, as on a real grid
    got = model.block_costs(occ, s, rows, r)
    want = _direct(occ, s, rows, r)
    assert got["blocks"] == want["blocks"] and got["tile_chunks"] == want["tile_chunks"]
    assert got["staged_per_token"] == pytest.approx(want["staged_per_token"])
    assert got["fill"] == pytest.approx(want["fill"])
