"""Where the public API's time goes on a GPU: the paper pipeline through ``cdo.build_grid`` +
``cdo.windowed_attention`` + ``torch.autograd.grad``, against the same kernels called directly.

    python scripts/profile_public.py [--config paper] [--out DIR]

Prints (and writes ``public_<config>.json`` and ``public_<config>.txt`` under --out):
- per piece (grid, fwd+bwd, pipeline) and path (public, direct): the CUDA-event median per
  call of back-to-back calls (what the report measures), the host time per call (perf_counter
  over calls that are not waited for; when it is the larger, the host is the bottleneck) and
  the synchronised wall time of one call;
- the pipeline with the garbage collector off (Python object churn);
- torch.profiler of the public pipeline: CPU ops by self time, kernels by device time, the
  number of launches per call and the GPU's busy fraction.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from benchmarks.inputs import make_inputs
from benchmarks.measure import machine_info, time_callable, timed_once
from benchmarks.methods import Ours, run_pass
from crossdepth_ops.backends import cuda as kernels

N_THETA, N_H, WINDOW = 360, 128, 5


def event_median_ms(fn: Callable[[], Any], repeats: int = 200) -> float:
    """Median of CUDA events around back-to-back calls (the report's timing)."""
    return time_callable(fn, torch.device("cuda"), repeats=repeats, warmup=10).median * 1e3


def host_us(fn: Callable[[], Any], calls: int = 200) -> float:
    """Host time per call: calls issued without waiting, divided (sync excluded)."""
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    t1 = time.perf_counter()
    torch.cuda.synchronize()
    return (t1 - t0) / calls * 1e6


def sync_wall_us(fn: Callable[[], Any], calls: int = 50) -> float:
    """Median wall time of one call from an idle GPU to its completion."""
    dev = torch.device("cuda")
    return statistics.median(timed_once(fn, dev) for _ in range(calls)) * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="paper")
    p.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", ".")))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dev = torch.device("cuda")
    inp = make_inputs(args.config, dev, torch.bfloat16, grid_backend="cuda")
    ours = Ours("cuda")
    t = inp.n_tokens
    valid = torch.ones(t, dtype=torch.bool, device=dev)
    n_cells = inp.n_frames * N_THETA * N_H
    scale = inp.q.shape[-1] ** -0.5
    g = inp.grid

    def direct_grid() -> Any:
        cell, _ = kernels.cylinder_bin(inp.points, inp.frame_id, valid, None, inp.n_frames,
                                       N_THETA, N_H)
        order, offsets, _ = kernels.bucket_sort(cell, n_cells)
        return cell, order, offsets

    def direct_attn(cell: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor) -> Any:
        geo = (cell, inp.image_id, order, offsets, N_THETA, N_H, WINDOW, True, scale)
        o, lse = kernels.windowed_attention_fwd(inp.q, inp.k, inp.v, *geo)
        return kernels.windowed_attention_bwd(inp.grad_out, inp.q, inp.k, inp.v, o, lse, *geo)

    pieces: dict[str, dict[str, Callable[[], Any]]] = {
        "public": {
            "grid": run_pass(ours, inp, "grid"),
            "fwd": run_pass(ours, inp, "fwd"),
            "fwd+bwd": run_pass(ours, inp, "fwd+bwd"),
            "pipeline": run_pass(ours, inp, "pipeline"),
        },
        "direct": {
            "grid": direct_grid,
            "fwd": lambda: kernels.windowed_attention_fwd(
                inp.q, inp.k, inp.v, g.cell, inp.image_id, g.order, g.offsets, N_THETA, N_H,
                WINDOW, True, scale),
            "fwd+bwd": lambda: direct_attn(g.cell, g.order, g.offsets),
            "pipeline": lambda: direct_attn(*direct_grid()),
        },
    }
    result: dict[str, Any] = {"config": args.config, "tokens": t,
                              "machine": machine_info(dev), "pieces": {}}
    lines = [f"== {args.config}: T = {t}, {torch.cuda.get_device_name()}, torch "
             f"{torch.__version__}"]
    lines.append(f"{'path':8s} {'piece':9s} {'events ms':>10s} {'host us':>9s} "
                 f"{'sync wall us':>13s}")
    for path, fns in pieces.items():
        for name, fn in fns.items():
            row = {"events_ms": event_median_ms(fn), "host_us": host_us(fn),
                   "sync_wall_us": sync_wall_us(fn)}
            result["pieces"][f"{path}/{name}"] = row
            lines.append(f"{path:8s} {name:9s} {row['events_ms']:10.4f} {row['host_us']:9.1f} "
                         f"{row['sync_wall_us']:13.1f}")
    pipe = pieces["public"]["pipeline"]
    gc.disable()
    try:
        nogc = {"events_ms": event_median_ms(pipe), "host_us": host_us(pipe)}
    finally:
        gc.enable()
    result["pieces"]["public/pipeline_nogc"] = nogc
    lines.append(f"public   pipe-nogc {nogc['events_ms']:10.4f} {nogc['host_us']:9.1f}")

    iters = 20
    for _ in range(5):
        pipe()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        t0 = time.perf_counter()
        for _ in range(iters):
            pipe()
        torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    prof.export_chrome_trace(str(args.out / f"trace_public_{args.config}.json"))
    events = prof.key_averages()
    kernels_us = sum(e.self_device_time_total for e in events
                     if e.device_type == torch.autograd.DeviceType.CUDA)
    launches = sum(e.count for e in events if e.key in ("cudaLaunchKernel", "cuLaunchKernel",
                                                        "cudaLaunchKernelExC",
                                                        "cudaMemsetAsync", "cudaMemcpyAsync"))
    result["profile"] = {"iters": iters, "wall_s": wall, "kernel_us_per_iter": kernels_us / iters,
                         "launches_per_iter": launches / iters,
                         "gpu_busy": kernels_us / 1e6 / wall}
    lines.append(f"profiler: {iters} pipelines in {wall * 1e3:.2f} ms (profiled), kernels "
                 f"{kernels_us / iters:.1f} us per pipeline, launches+memsets "
                 f"{launches / iters:.1f} per pipeline, GPU busy {kernels_us / 1e6 / wall:.0%}")
    lines.append(events.table(sort_by="self_cpu_time_total", row_limit=40,
                              max_name_column_width=70))
    lines.append(events.table(sort_by="self_device_time_total", row_limit=20,
                              max_name_column_width=70))
    text = "\n".join(lines)
    print(text)
    (args.out / f"public_{args.config}.txt").write_text(text + "\n")
    (args.out / f"public_{args.config}.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
