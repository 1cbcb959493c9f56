"""Per-kernel GPU time of the cuda backend's pipeline (torch.profiler, CUPTI), for tuning.

    python scripts/profile_cuda.py [--configs paper,4x,1M] [--out DIR]

For each config: bin + sort + attention fwd + bwd through the public API (``cdo.build_grid``,
``cdo.windowed_attention``, ``torch.autograd.grad``; bfloat16, H = 8, C = 48), 20 (paper,
2x), 5 (4x) or 2 (1M: attention only) iterations under torch.profiler; prints each kernel's
count and mean device time, and writes ``profile_<config>.txt`` and one chrome trace of the
paper config under --out. Kernel names feed ``ncu --kernel-name`` (``--plain N`` runs the
step N times without the profiler, for ncu; see scripts/ncu_source_summary.py).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

import crossdepth_ops as cdo
from crossdepth_ops.rigs import make_rig

HEADS, DIM = 8, 48


def profile_config(config: str, out: Path, plain: int = 0) -> str:
    """Profile one config; returns the printed table. With ``plain`` > 0, run the step that
    many times without torch.profiler (for ncu, which must own the kernels' counters)."""
    dev = torch.device("cuda")
    pts, img, _ = (x.to(dev) for x in make_rig(config, seed=0).packed())
    n = pts.shape[0]
    grid = cdo.build_grid(pts, img, n_frames=1, backend="cuda")
    q, k, v = (torch.randn(n, HEADS, DIM, device=dev, dtype=torch.bfloat16).requires_grad_()
               for _ in range(3))
    go = torch.randn_like(q)
    attention_only = config == "1M"

    def step() -> None:
        g = grid if attention_only else cdo.build_grid(pts, img, n_frames=1, backend="cuda")
        out = cdo.windowed_attention(q, k, v, g, backend="cuda")
        torch.autograd.grad(out, (q, k, v), go)

    if plain:
        for _ in range(plain):
            step()
        torch.cuda.synchronize()
        return f"== {config}: {plain} plain steps"
    iters = {"paper": 20, "2x": 20, "4x": 5}.get(config, 2)
    for _ in range(3):
        step()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            step()
        torch.cuda.synchronize()
    if config == "paper":
        prof.export_chrome_trace(str(out / "trace_paper.json"))
    table = prof.key_averages().table(sort_by="self_device_time_total", row_limit=25,
                                      max_name_column_width=90)
    text = f"== {config}: T = {n}, {iters} iterations\n{table}\n"
    (out / f"profile_{config}.txt").write_text(text)
    return text


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--configs", default="paper,4x,1M")
    p.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", ".")))
    p.add_argument("--plain", type=int, default=0,
                   help="run this many steps without torch.profiler (under ncu)")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for config in args.configs.split(","):
        print(profile_config(config, args.out, args.plain), flush=True)


if __name__ == "__main__":
    main()
