"""The tiled kernels' launch layout through the built library, without a GPU.

``torch.ops.crossdepth_ops.cuda_tiled_layout(T, H, C, n_theta, n_h, window, n_frames,
backward=False, strip=None, heads=None, warps=None, pipelined=None)`` returns [cells per strip
S, heads per block G, strips, warps per block W, pipelined staging 1|0]: host code of the
extension (csrc/cuda/layout.h behind csrc/register.cpp), no tensors and no device. Checked
against the table of recorded layouts that test_cuda_layout_host.py checks the header itself
against, the optional arguments standing for the table's overrides, and for its errors. The op
comes from ``crossdepth_ops._C`` where it is built, or from the library at
``CROSSDEPTH_OPS_CUDA_LIB`` (``scripts/build_cuda_check.sh`` runs this file that way): the
``layout_op`` fixture of conftest.py, a skip where neither is there.
"""

from __future__ import annotations

import pytest

from .test_cuda_layout_host import SIZES, expected_layout, layout_table


def _op_args(row: dict[str, int]) -> tuple[tuple, dict]:
    sizes = tuple(row[key] for key in SIZES[:-1]) + (bool(row["backward"]),)
    kwargs = {key: row[key] for key in ("strip", "heads", "warps") if row[key]}
    if row["pipelined"] >= 0:
        kwargs["pipelined"] = bool(row["pipelined"])
    return sizes, kwargs


def test_op_reproduces_the_recorded_layouts(layout_op):
    """cuda_tiled_layout of the built library gives every recorded layout, its optional
    arguments standing for the overrides."""
    wrong = []
    for row in layout_table():
        args, kwargs = _op_args(row)
        got = tuple(layout_op(*args, **kwargs))
        if got != expected_layout(row):
            wrong.append((row, got))
    assert not wrong, f"{len(wrong)} layouts differ, e.g. {wrong[:3]}"


def test_op_default_is_the_forward(layout_op):
    assert list(layout_op(92_160, 8, 48, 360, 128, 5, 1)) == [8, 4, 45 * 128, 8, 0]
    assert list(layout_op(92_160, 8, 48, 360, 128, 5, 1, True)) == [8, 2, 45 * 128, 4, 1]


@pytest.mark.parametrize(
    ("kwargs", "backward", "message"),
    [
        ({"strip": 0}, False, "strip must be in"),
        ({"strip": 17}, False, "strip must be in"),
        ({"heads": 3}, False, "heads must be 1, 2 or 4"),
        ({"warps": 6}, False, "warps must be 4 or 8"),
        ({"warps": 8}, True, "warps must be 4"),
    ],
)
def test_op_rejects_invalid_overrides(layout_op, kwargs, backward, message):
    with pytest.raises(RuntimeError, match=message):
        layout_op(92_160, 8, 48, 360, 128, 5, 1, backward, **kwargs)


def test_op_rejects_invalid_sizes(layout_op):
    with pytest.raises(RuntimeError, match="an odd window"):
        layout_op(100, 8, 48, 360, 128, 4, 1)
