"""The tiled kernels' launch layout (csrc/cuda/tile.cuh tiled_layout), without a GPU.

``torch.ops.crossdepth_ops.cuda_tiled_layout(T, H, C, n_theta, n_h, window, n_frames,
backward=False)`` returns [cells per strip S, heads per block G, strips, warps per block W,
pipelined staging 1|0]: host code of the extension, no tensors and no device, so it runs
wherever the extension loads. The op comes from ``crossdepth_ops._C`` where it is built, or
from the library at ``CROSSDEPTH_OPS_CUDA_LIB`` (``scripts/build_cuda_check.sh`` runs this file
that way, in CI, against the CUDA torch it builds with): the ``layout_op`` fixture of
conftest.py. Skipped where neither is there.
"""

from __future__ import annotations

import pytest


def _set_tiled_env(monkeypatch, **values: str | None) -> None:
    """CROSSDEPTH_OPS_CUDA_TILED_<NAME> set to each value, or unset where it is None."""
    for name, val in values.items():
        var = f"CROSSDEPTH_OPS_CUDA_TILED_{name.upper()}"
        if val is None:
            monkeypatch.delenv(var, raising=False)
        else:
            monkeypatch.setenv(var, val)


@pytest.mark.parametrize(
    ("tokens", "n_theta", "n_h", "window", "env", "warps", "backward", "expected"),
    [
        # (S, G, n_strips, W), then pipe = 0 (forced plain); W forced by
        # CROSSDEPTH_OPS_CUDA_TILED_WARPS=4|8, else 8 for the forward (4 where its strips are
        # one cell, S = 1) and 4 for the backward passes
        (5_760, 360, 128, 5, None, "4", False, (8, 4, 45 * 128, 4)),  # paper: 0.125 per cell
        (92_160, 360, 128, 5, None, "4", False, (4, 4, 90 * 128, 4)),  # 4x: 2 per cell
        (1_044_480, 360, 128, 5, None, "4", False, (1, 2, 360 * 128, 4)),  # 1M: 22.7 per cell
        (4_000_000, 360, 128, 5, None, "4", False, (1, 1, 360 * 128, 4)),
        (10, 9, 2, 7, None, "4", False, (3, 4, 3 * 2, 4)),  # S + 2r <= n_theta: 8 clamped to 3
        (10, 3, 2, 5, None, "4", False, (1, 4, 3 * 2, 4)),  # no strip fits: 1
        (100, 3, 2, 5, None, "4", False, (1, 2, 3 * 2, 4)),  # 17 per cell: two tiles, G = 2
        (92_160, 360, 128, 5, "16", "4", False, (16, 2, 23 * 128, 4)),  # 360 = 22 x 16 + 8
        (92_160, 13, 4, 5, "16", "4", False, (9, 1, 2 * 4, 4)),  # forced, clamped to 13 - 4
        # W = 8: strips of at most 16 tokens on average, G = 4 up to two tiles, 2 up to four
        (5_760, 360, 128, 5, None, "8", False, (8, 4, 45 * 128, 8)),
        (92_160, 360, 128, 5, None, "8", False, (8, 4, 45 * 128, 8)),  # 4x: 16 per strip of 8
        (1_044_480, 360, 128, 5, None, "8", False, (1, 4, 360 * 128, 8)),  # 1M: two tiles
        (1_044_480, 360, 128, 5, "2", "8", False, (2, 2, 180 * 128, 8)),  # three tiles
        (1_044_480, 360, 128, 5, "4", "8", False, (4, 1, 90 * 128, 8)),  # six tiles
        (100, 3, 2, 5, None, "8", False, (1, 4, 3 * 2, 8)),  # 17 per cell: two tiles, G = 4
        # unset (or not 4 or 8): the forward takes W = 8 where S > 1, else 4; the backward
        # passes W = 4
        (92_160, 360, 128, 5, None, None, False, (8, 4, 45 * 128, 8)),
        (92_160, 360, 128, 5, None, None, True, (8, 4, 45 * 128, 4)),  # 4W tokens a strip
        (1_044_480, 360, 128, 5, None, None, False, (1, 2, 360 * 128, 4)),  # 1M: S = 1
        (1_044_480, 360, 128, 5, None, None, True, (1, 2, 360 * 128, 4)),
        (1_044_480, 360, 128, 5, "2", None, False, (2, 2, 180 * 128, 8)),  # forced S = 2
        (92_160, 360, 128, 5, "1", None, False, (1, 4, 360 * 128, 4)),  # forced S = 1
        (10, 3, 2, 5, None, None, False, (1, 4, 3 * 2, 4)),  # no strip fits: S = 1, W = 4
        (10, 9, 2, 7, None, None, False, (3, 4, 3 * 2, 8)),  # clamped to S = 3: W = 8
        (92_160, 360, 128, 5, None, "x", False, (8, 4, 45 * 128, 8)),
        (92_160, 360, 128, 5, None, "x", True, (8, 4, 45 * 128, 4)),
        # the backward passes: strips of at most 4 W tokens on average (16 with W = 4)
        (184_320, 360, 128, 5, None, None, True, (4, 4, 90 * 128, 4)),  # 4 per cell
        (184_320, 360, 128, 5, None, "4", False, (2, 4, 180 * 128, 4)),  # the forward: 2 W
        (368_640, 360, 128, 5, None, None, True, (2, 4, 180 * 128, 4)),  # 8 per cell
        (737_280, 360, 128, 5, None, None, True, (1, 4, 360 * 128, 4)),  # 16 per cell
        # forced W applies to the backward passes too
        (92_160, 360, 128, 5, None, "8", True, (8, 4, 45 * 128, 8)),
        (1_044_480, 360, 128, 5, None, "4", True, (1, 2, 360 * 128, 4)),
    ],
)
def test_tiled_layout_follows_mean_occupancy(layout_op, monkeypatch, tokens, n_theta, n_h,
                                             window, env, warps, backward, expected):
    """Strip width S: the largest of 8, 4, 2 with at most 2 W tokens per strip on average
    in the forward, 4 W in the backward passes (else 1), at most n_theta - 2r; heads per
    block G from the tiles per strip (8 heads, C = 48) and the warps per block W (unless
    forced: the forward's 8, or 4 where S = 1, and the backward's 4), with the plain staging
    (CROSSDEPTH_OPS_CUDA_TILED_PIPE=0)."""
    _set_tiled_env(monkeypatch, heads=None, pipe="0", strip=env, warps=warps)
    assert tuple(layout_op(tokens, 8, 48, n_theta, n_h, window, 1, backward)) == (*expected, 0)
    if not backward:  # the default argument is the forward's layout
        assert tuple(layout_op(tokens, 8, 48, n_theta, n_h, window, 1)) == (*expected, 0)


@pytest.mark.parametrize(
    ("pipe", "dim", "sorted_space", "heads", "strip", "backward", "expected"),
    [
        ("1", 48, "0", None, None, False, (8, 2, 45 * 128, 8, 1)),  # G = 4 capped to 2
        ("1", 128, "0", None, None, False, (8, 1, 45 * 128, 8, 1)),  # C > 64: G = 1
        ("1", 48, "0", "4", None, False, (8, 4, 45 * 128, 8, 1)),  # a forced G stays
        ("1", 48, "1", None, None, False, (8, 4, 45 * 128, 8, 0)),  # sorted space: plain, G = 4
        ("1", 48, "0", None, None, True, (8, 2, 45 * 128, 4, 1)),  # the backward: G = 2 as well
        # unset: the backward passes pipelined, the forward where S = 1 only
        (None, 48, "0", None, None, True, (8, 2, 45 * 128, 4, 1)),
        (None, 48, "0", None, None, False, (8, 4, 45 * 128, 8, 0)),  # S = 8: plain, G = 4
        # S = 1: pipelined; C = 48: G = 1, so its two buffers leave room for 4 blocks an SM
        (None, 48, "0", None, "1", False, (1, 1, 360 * 128, 4, 1)),
        (None, 32, "0", None, "1", False, (1, 2, 360 * 128, 4, 1)),  # C = 32: 2 heads fit
        (None, 48, "0", None, "1", True, (1, 2, 360 * 128, 4, 1)),  # the backward keeps 2
        (None, 48, "0", "2", "1", False, (1, 2, 360 * 128, 4, 1)),  # a forced G stays
        (None, 48, "1", None, None, True, (8, 4, 45 * 128, 4, 0)),  # sorted space: plain
        ("0", 48, "0", None, None, True, (8, 4, 45 * 128, 4, 0)),  # forced off
        ("0", 48, "0", None, "1", False, (1, 4, 360 * 128, 4, 0)),
        # C > 64 in the backward: the pipelined G is 1 (one buffer of 2 heads was the plain cap)
        (None, 96, "0", None, None, True, (8, 1, 45 * 128, 4, 1)),
        (None, 96, "0", None, None, False, (8, 2, 45 * 128, 8, 0)),  # the forward: plain, G = 2
        (None, 48, "0", "4", None, True, (8, 4, 45 * 128, 4, 1)),  # a forced G stays
        ("1", 48, "1", None, None, True, (8, 4, 45 * 128, 4, 0)),  # sorted space wins over =1
    ],
)
def test_tiled_pipelined_layout_caps_heads(layout_op, monkeypatch, pipe, dim, sorted_space,
                                           heads, strip, backward, expected):
    """Pipelined (CROSSDEPTH_OPS_CUDA_TILED_PIPE=1, or unset for the backward passes and the
    forward with one-cell strips) the tiled layouts at 4x (T = 92,160, 8 heads) take at most
    2 heads per block (1 for C > 64) unless G is forced, so their two staged buffers fit where
    one buffer of 4 heads did, and the forward with 4 warps a block at C = 48 takes 1 (room
    for the 4 blocks an SM its registers are budgeted for); sorted space and
    CROSSDEPTH_OPS_CUDA_TILED_PIPE=0 keep the plain layout. The fifth element says whether the
    staging is pipelined (1) or plain (0)."""
    _set_tiled_env(monkeypatch, strip=strip, heads=heads, pipe=pipe, warps=None,
                   sorted=sorted_space)
    assert tuple(layout_op(92_160, 8, dim, 360, 128, 5, 1, backward)) == expected
