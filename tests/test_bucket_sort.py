"""bucket_sort: stable order, CSR offsets, max occupancy (docs/spec.md section 2)."""

from __future__ import annotations

import torch

import crossdepth_ops as cdo


def test_hand_worked(cpu_backend):
    cell = torch.tensor([3, -1, 1, 3, 0, -1, 1])
    order, offsets, kmax = cdo.bucket_sort(cell, 5, return_max_occupancy=True, backend=cpu_backend)
    assert order.tolist() == [4, 2, 6, 0, 3, 1, 5]
    assert offsets.tolist() == [0, 1, 3, 3, 5, 5]
    assert kmax.dim() == 0 and int(kmax) == 2
    assert order.dtype == offsets.dtype == torch.int64


def test_all_tokens_in_one_cell(cpu_backend):
    cell = torch.full((1000,), 7)
    order, offsets, kmax = cdo.bucket_sort(cell, 10, return_max_occupancy=True, backend=cpu_backend)
    assert torch.equal(order, torch.arange(1000))
    assert offsets.tolist() == [0] * 8 + [1000] * 3
    assert int(kmax) == 1000


def test_all_invalid(cpu_backend):
    cell = torch.full((5,), -1)
    order, offsets, kmax = cdo.bucket_sort(cell, 3, return_max_occupancy=True, backend=cpu_backend)
    assert order.tolist() == [0, 1, 2, 3, 4]
    assert offsets.tolist() == [0, 0, 0, 0]
    assert int(kmax) == 0


def test_random_against_definition(cpu_backend):
    g = torch.Generator().manual_seed(0)
    n_cells = 997
    cell = torch.randint(-1, n_cells, (20000,), generator=g)
    order, offsets = cdo.bucket_sort(cell, n_cells, backend=cpu_backend)
    key = torch.where(cell >= 0, cell, n_cells)
    expect = sorted(range(cell.numel()), key=lambda t: (int(key[t]), t))
    assert order.tolist() == expect
    counts = torch.bincount(cell[cell >= 0], minlength=n_cells)
    assert offsets[1:].diff().tolist() == counts[1:].tolist()
    assert int(offsets[-1]) == int((cell >= 0).sum())
    for c in (0, 5, n_cells - 1):
        members = order[offsets[c] : offsets[c + 1]]
        assert (cell[members] == c).all()


def test_empty(cpu_backend):
    order, offsets = cdo.bucket_sort(torch.zeros(0, dtype=torch.int64), 4, backend=cpu_backend)
    assert order.shape == (0,) and offsets.tolist() == [0] * 5
