"""What a block shape of the tiled kernels costs on a rig, from the grid alone (CPU, no GPU).

The tiled kernels give each block a strip of S cells of one grid row (tile.cuh Strip) and
stage the strip's window, (S + 2r) x (2r + 1) cells, in chunks of 64 keys. This script
counts, for strips of S cells and for blocks of S x R cells (R grid rows: not built, a
design question), on a rig of crossdepth_ops.rigs:

- blocks: blocks with at least one token;
- staged/token: keys staged per query token (window keys summed over blocks / T; each
  staged key is read from global memory once per block and head);
- fill: query tokens / (16-row tiles x 16), the share of MMA rows that hold a token;
- tile-chunks: sum over blocks of tiles x chunks (64-key chunks of the block's window),
  the MMA work of one head before chunk skipping.

    python scripts/block_cost_model.py --configs 4x,1M
"""

from __future__ import annotations

import argparse
import math

import torch

import crossdepth_ops as cdo
from crossdepth_ops.rigs import make_rig

ROWS = 16  # rows of a tile (tile.cuh kRowsPerWarp)
CHUNK = 64  # keys of a chunk (tile.cuh kKeyChunk)
SHAPES = ((1, 1), (4, 1), (8, 1), (16, 1), (4, 2), (8, 2), (4, 4), (8, 4))


def block_costs(occ: torch.Tensor, s: int, rows: int, r: int) -> dict[str, float]:
    """Costs of blocks of `s` x `rows` cells over one frame's occupancy.

    Args:
        occ: (n_h, n_theta) tokens per cell (theta wraps, h does not).
        s, rows: cells per block along theta and h.
        r: window radius (window = 2r + 1).

    Returns:
        blocks, staged_per_token, fill, tile_chunks.
    """
    n_h, n_theta = occ.shape
    # window sums by 2D prefix sums over occ padded by r cells around theta (wrapping)
    pad = torch.cat([occ[:, -r:], occ, occ[:, :r]], dim=1) if r > 0 else occ
    pre = torch.zeros(n_h + 1, pad.shape[1] + 1, dtype=torch.float64)
    pre[1:, 1:] = pad.double().cumsum(0).cumsum(1)

    def box(h0: int, h1: int, t0: int, t1: int) -> float:  # pad rows [h0, h1), cols [t0, t1)
        return float(pre[h1, t1] - pre[h0, t1] - pre[h1, t0] + pre[h0, t0])

    blocks, staged, tiles, work = 0, 0.0, 0, 0
    for h0 in range(0, n_h, rows):
        h1 = min(n_h, h0 + rows)
        for t0 in range(0, n_theta, s):
            t1 = min(n_theta, t0 + s)
            q = box(h0, h1, t0 + r, t1 + r)
            if q == 0:
                continue
            keys = box(max(0, h0 - r), min(n_h, h1 + r), t0, t1 + 2 * r)
            n_tiles = math.ceil(q / ROWS)
            blocks += 1
            staged += keys
            tiles += n_tiles
            work += n_tiles * math.ceil(keys / CHUNK)
    t = float(occ.sum())
    return {"blocks": blocks, "staged_per_token": staged / t, "fill": t / (ROWS * tiles),
            "tile_chunks": work}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", default="4x,1M", help="rigs of crossdepth_ops.rigs")
    parser.add_argument("--n-theta", type=int, default=360)
    parser.add_argument("--n-h", type=int, default=128)
    parser.add_argument("--window", type=int, default=5)
    args = parser.parse_args()
    for config in args.configs.split(","):
        pts, img, _ = make_rig(config, seed=0).packed()
        grid = cdo.build_grid(pts, img, n_frames=1, n_theta=args.n_theta, n_h=args.n_h,
                              window=args.window, backend="torch")
        occ = grid.offsets.diff().reshape(args.n_h, args.n_theta)
        busy = occ[occ > 0].double()
        print(f"{config}: T {int(occ.sum())}, occupied cells {busy.numel()}, "
              f"mean occupancy {float(busy.mean()):.2f}, max {int(occ.max())}")
        for s, rows in SHAPES:
            c = block_costs(occ, s, rows, args.window // 2)
            print(f"  {s:2d} x {rows}: blocks {c['blocks']:6d}, staged/token "
                  f"{c['staged_per_token']:5.1f}, fill {c['fill']:.2f}, "
                  f"tile-chunks {c['tile_chunks']:7d}")


if __name__ == "__main__":
    main()
