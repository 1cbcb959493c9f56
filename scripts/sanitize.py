"""Run every CUDA kernel of crossdepth_ops under compute-sanitizer (memcheck and racecheck).

    python scripts/sanitize.py            # both tools, each over a fresh process
    python scripts/sanitize.py --ops      # the workload alone (what the tools run)

The workload is a small rig (a few hundred tokens over two frames, some invalid, a cell
shared by many tokens) through cylinder_bin -> bucket_sort -> window_neighbors ->
attention forward -> backward, for float32 and bfloat16, with and without a fixed h_range,
and the tiled tensor-core forward and backward in bfloat16 (also pipelined).
Exits non-zero when a tool reports an error.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys

import torch


def run_ops() -> None:
    """Every op of the cuda backend once per configuration, synchronising at the end."""
    from crossdepth_ops.backends import cuda as k

    dev = torch.device("cuda")
    reason = k.availability(dev)
    if reason is not None:
        raise SystemExit(reason)
    g = torch.Generator().manual_seed(0)
    n = 500
    points = torch.randn(n, 3, generator=g) * 4
    points[::23] = float("nan")
    points[100:160] = torch.tensor([2.0, 1.0, 0.3])  # one crowded cell
    points, image_id = points.to(dev), torch.randint(0, 4, (n,), generator=g).to(dev)
    frame_id = torch.randint(0, 2, (n,), generator=g).to(dev)
    valid = (torch.rand(n, generator=g) > 0.1).to(dev)
    n_theta, n_h, window = 12, 5, 5
    for h_range in (None, torch.tensor([[-1.0, 1.0], [-2.0, 0.5]], device=dev)):
        cell, _ = k.cylinder_bin(points, frame_id, valid, h_range, 2, n_theta, n_h)
        order, offsets, _ = k.bucket_sort(cell, 2 * n_h * n_theta)
        nbr_offsets, nbr_index = k.window_neighbors(cell, image_id, order, offsets, n_theta,
                                                    n_h, window, True)
        assert nbr_index.numel() > 0
        for dtype in (torch.float32, torch.bfloat16):
            q, k_, v = (torch.randn(n, 3, 40, generator=g).to(dev, dtype) for _ in range(3))
            geo = (cell, image_id, order, offsets, n_theta, n_h, window, True, 0.2)
            out, lse = k.windowed_attention_fwd(q, k_, v, *geo)
            k.windowed_attention_bwd(torch.randn_like(out), q, k_, v, out, lse, *geo)
        # the tiled tensor-core forward (bf16, C = 48; the crowded cell spans several tiles)
        q, k_, v = (torch.randn(n, 2, 48, generator=g).to(dev, torch.bfloat16) for _ in range(3))
        geo = (cell, image_id, order, offsets, n_theta, n_h, window, True, 0.2)
        ops = torch.ops.crossdepth_ops
        # (strip width, sorted space, warps per block, pipelined staging, heads per block):
        # strips of 1, 3 and 4 cells, in token and in sorted space, with 4 and 8 warps per
        # block, plain; then pipelined (cp.async staging) with 2 and 4 heads per block
        layouts = (("1", "0", "4", "0", "auto"), ("3", "1", "4", "0", "auto"),
                   ("4", "0", "4", "0", "auto"), ("4", "1", "4", "0", "auto"),
                   ("1", "0", "8", "0", "auto"), ("4", "1", "8", "0", "auto"),
                   ("1", "0", "4", "1", "auto"), ("4", "0", "8", "1", "auto"),
                   ("4", "0", "8", "1", "4"))
        names = ("STRIP", "SORTED", "WARPS", "PIPE", "HEADS")
        for layout in layouts:
            for name, val in zip(names, layout, strict=True):
                os.environ[f"CROSSDEPTH_OPS_CUDA_TILED_{name}"] = val
            out, lse = ops.cuda_windowed_attention_fwd_tiled(q, k_, v, *geo)
            ops.cuda_windowed_attention_bwd_tiled(torch.randn_like(out), q, k_, v, out, lse,
                                                  *geo)
        for name in names:
            os.environ.pop(f"CROSSDEPTH_OPS_CUDA_TILED_{name}")
    torch.cuda.synchronize()
    print("crossdepth_ops sanitize workload: done")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ops", action="store_true", help="run the workload only")
    args = parser.parse_args()
    if args.ops:
        run_ops()
        return 0
    tool = shutil.which("compute-sanitizer")
    if tool is None:
        print("compute-sanitizer not found on PATH", file=sys.stderr)
        return 2
    failed = []
    for name in ("memcheck", "racecheck"):
        cmd = [tool, "--tool", name, "--error-exitcode", "1", sys.executable, __file__, "--ops"]
        print("$", " ".join(cmd), flush=True)
        if subprocess.run(cmd, check=False).returncode != 0:
            failed.append(name)
    print("compute-sanitizer:", "FAILED " + ", ".join(failed) if failed else "clean")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
