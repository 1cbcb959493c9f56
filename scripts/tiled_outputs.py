"""Outputs of the cuda backend's attention kernels on a seeded rig, saved or compared bit for bit.

    PYTHONPATH=. python scripts/tiled_outputs.py save FILE [--configs 2x,4x]
    PYTHONPATH=. python scripts/tiled_outputs.py compare FILE_A FILE_B

For a kernel change that claims bit-identical results (the same fragment values, the same
summation order): run ``save`` in the build before and in the build after (two trees, e.g.
scripts/device_ab.sh's /tmp/ab_A and /tmp/ab_B), then ``compare``. ``save`` runs, per config,
the forward and the backward with each kernel forced (CROSSDEPTH_OPS_CUDA_FWD / _BWD = warp,
tiled) on bfloat16 q, k, v, grad_out drawn from a fixed seed, and writes out, lse, dq, dk, dv
of each. ``compare`` prints, per tensor, whether the two files agree bit for bit (and the
largest absolute difference where not) and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import sys

import torch

import crossdepth_ops as cdo
from benchmarks.cuda_timing import DIM, HEADS, N_H, N_THETA, WINDOW, env_set
from crossdepth_ops.backends import cuda as kernels
from crossdepth_ops.rigs import make_rig


def outputs(config: str) -> dict[str, torch.Tensor]:
    """Every kernel variant's outputs on config's rig: {"<config>/<fwd|bwd>_<algo>/<name>": t}."""
    dev = torch.device("cuda")
    pts, img, _ = (x.to(dev) for x in make_rig(config, seed=0).packed())
    grid = cdo.build_grid(pts, img, n_frames=1, backend="cuda")
    gen = torch.Generator(device=dev).manual_seed(0)
    q, k, v, go = (
        torch.randn(pts.shape[0], HEADS, DIM, device=dev, dtype=torch.bfloat16, generator=gen)
        for _ in range(4)
    )
    geo = (grid.cell, grid.image_id, grid.order, grid.offsets, N_THETA, N_H, WINDOW, True,
           DIM**-0.5)
    res: dict[str, torch.Tensor] = {}
    for algo in ("warp", "tiled"):
        with env_set({"CROSSDEPTH_OPS_CUDA_FWD": algo}):
            out, lse = kernels.windowed_attention_fwd(q, k, v, *geo)
        res[f"{config}/fwd_{algo}/out"], res[f"{config}/fwd_{algo}/lse"] = out, lse
    out, lse = res[f"{config}/fwd_warp/out"], res[f"{config}/fwd_warp/lse"]
    for algo in ("warp", "tiled"):
        with env_set({"CROSSDEPTH_OPS_CUDA_BWD": algo}):
            grads = kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo)
        for name, t in zip(("dq", "dk", "dv"), grads, strict=True):
            res[f"{config}/bwd_{algo}/{name}"] = t
    return {key: t.cpu() for key, t in res.items()}


def _bits(t: torch.Tensor) -> torch.Tensor:
    """t's bit patterns as integers of its element size (so -0.0 != 0.0 and NaNs compare)."""
    ints = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}
    return t.contiguous().view(ints[t.element_size()])


def compare(file_a: str, file_b: str) -> int:
    """Print the per-tensor verdict; 0 where every tensor agrees bit for bit, else 1."""
    a, b = torch.load(file_a), torch.load(file_b)
    bad = 0
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            print(f"{key}: only in {'A' if key in a else 'B'}")
            bad += 1
            continue
        same = (a[key].shape == b[key].shape and a[key].dtype == b[key].dtype
                and torch.equal(_bits(a[key]), _bits(b[key])))
        if same:
            print(f"{key}: bit-identical")
        else:
            diff = (a[key].float() - b[key].float()).abs().max().item()
            print(f"{key}: DIFFERS (max abs difference {diff:.3g})")
            bad += 1
    print(f"{len(set(a) | set(b)) - bad} of {len(set(a) | set(b))} tensors bit-identical")
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("file")
    s.add_argument("--configs", default="2x,4x")
    c = sub.add_parser("compare")
    c.add_argument("file_a")
    c.add_argument("file_b")
    args = ap.parse_args()
    if args.cmd == "compare":
        sys.exit(compare(args.file_a, args.file_b))
    res: dict[str, torch.Tensor] = {}
    for config in args.configs.split(","):
        res |= outputs(config)
    torch.save(res, args.file)
    print(f"saved {len(res)} tensors to {args.file}")


if __name__ == "__main__":
    main()
