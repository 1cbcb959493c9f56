"""Quick timings of the cuda backend kernels (CUDA events, medians) at paper, 2x, 4x and 1M.

    python benchmarks/cuda_timing.py        # writes $OUT/timing_cuda.json (or ./)

Times bin + sort, attention fwd, bwd, fwd+bwd, the whole pipeline eagerly, through the
public API, and replayed from a CUDA graph, and dense flash SDPA fwd+bwd on the same q, k, v;
and the two forward kernels side by side (``fwd_warp_ms``: lane groups per (query, head);
``fwd_tiled_ms``: a block per (strip of cells, heads) on tensor cores), chosen with the raw
ops' ``kernel`` argument, and the two backward kernels likewise (``bwd_warp_ms``,
``bwd_tiled_ms``), each in its default configuration (csrc/cuda/layout.h).
CUDA_TIMING_CONFIGS (comma-separated rig names) picks a subset of the configs.
At 1M only the attention kernels are timed. The JSON is rewritten after every config.
"""

from __future__ import annotations

import json
import os
import statistics
from collections.abc import Callable

import torch
import torch.nn.functional as F

import crossdepth_ops as cdo
from crossdepth_ops.backends import cuda as kernels
from crossdepth_ops.rigs import make_rig

N_THETA, N_H, WINDOW, HEADS, DIM = 360, 128, 5, 8, 48
KERNELS = ("warp", "tiled")


def bench(fn: Callable[[], object], iters: int = 200, warm: int = 20) -> float:
    """Median milliseconds of fn between CUDA events."""
    for _ in range(warm):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(iters):
        start = torch.cuda.Event(enable_timing=True)
        end = torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def _rel_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| in float32."""
    return ((a.float() - b.float()).norm() / b.float().norm()).item()


def time_fwd_kernels(q, k, v, geo, iters: int) -> dict:
    """Median ms of the warp and the tiled forward on the same inputs (q, k, v (T, H, C) bf16;
    geo the grid arguments and scale of the raw op), and the tiled kernel's relative
    difference to the warp kernel's output."""
    r, outs = {}, {}
    for kernel in KERNELS:
        outs[kernel] = kernels.windowed_attention_fwd(q, k, v, *geo, kernel=kernel)[0]
        r[f"fwd_{kernel}_ms"] = bench(
            lambda kernel=kernel: kernels.windowed_attention_fwd(q, k, v, *geo, kernel=kernel),
            iters,
        )
    r["fwd_tiled_vs_warp_rel_diff"] = _rel_diff(outs["tiled"], outs["warp"])
    return r


def time_bwd_kernels(q, k, v, geo, iters: int) -> dict:
    """Median ms of the warp and the tiled backward on the same inputs (as time_fwd_kernels),
    and the largest relative difference of dq, dk, dv between them."""
    out, lse = kernels.windowed_attention_fwd(q, k, v, *geo)
    go = torch.randn_like(q)
    r, grads = {}, {}
    for kernel in KERNELS:
        grads[kernel] = kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo,
                                                       kernel=kernel)
        r[f"bwd_{kernel}_ms"] = bench(
            lambda kernel=kernel: kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo,
                                                                 kernel=kernel),
            iters,
        )
    r["bwd_tiled_vs_warp_rel_diff"] = max(
        _rel_diff(t, w) for t, w in zip(grads["tiled"], grads["warp"], strict=True)
    )
    return r


def time_config(config: str, iters: int, dev: torch.device) -> dict:
    """The timings of one rig (bf16, H = 8, C = 48), in ms, with its sizes."""
    pts, img, fid = (x.to(dev) for x in make_rig(config, seed=0).packed())
    n = pts.shape[0]
    valid = torch.ones(n, dtype=torch.bool, device=dev)
    n_cells = N_THETA * N_H
    grid = cdo.build_grid(pts, img, n_frames=1, backend="cuda")
    if config == "1M":
        q, k, v = (torch.randn(n, HEADS, DIM, device=dev, dtype=torch.bfloat16) for _ in range(3))
        geo = (
            grid.cell,
            grid.image_id,
            grid.order,
            grid.offsets,
            N_THETA,
            N_H,
            WINDOW,
            True,
            DIM**-0.5,
        )
        r = {"T": n, "kmax": int(grid.max_occupancy), **time_fwd_kernels(q, k, v, geo, iters)}
        r |= time_bwd_kernels(q, k, v, geo, iters)
        return r
    nbr_off, nbr_idx = cdo.window_neighbors(grid, backend="cuda")
    cnt = nbr_off.diff().float()
    q, k, v = (torch.randn(n, HEADS, DIM, device=dev, dtype=torch.bfloat16) for _ in range(3))
    go = torch.randn_like(q)
    scale = DIM**-0.5
    geo = (grid.cell, grid.image_id, grid.order, grid.offsets, N_THETA, N_H, WINDOW, True, scale)
    out, lse = kernels.windowed_attention_fwd(q, k, v, *geo)

    def grid_build():
        cell, _ = kernels.cylinder_bin(pts, fid, valid, None, 1, N_THETA, N_H)
        return kernels.bucket_sort(cell, n_cells)

    def fwd():
        return kernels.windowed_attention_fwd(q, k, v, *geo)

    def bwd():
        return kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo)

    def fwdbwd():
        o, l_ = kernels.windowed_attention_fwd(q, k, v, *geo)
        return kernels.windowed_attention_bwd(go, q, k, v, o, l_, *geo)

    def pipeline():
        cell, _ = kernels.cylinder_bin(pts, fid, valid, None, 1, N_THETA, N_H)
        order, offsets, _ = kernels.bucket_sort(cell, n_cells)
        g2 = (cell, img, order, offsets, N_THETA, N_H, WINDOW, True, scale)
        o, l_ = kernels.windowed_attention_fwd(q, k, v, *g2)
        return kernels.windowed_attention_bwd(go, q, k, v, o, l_, *g2)

    def public_pipeline():
        qq, kk, vv = (x.detach().requires_grad_(True) for x in (q, k, v))
        g = cdo.build_grid(pts, img, n_frames=1, backend="cuda")
        o = cdo.windowed_attention(qq, kk, vv, g, backend="cuda")
        torch.autograd.grad(o, (qq, kk, vv), go)

    r = {
        "T": n,
        "pairs": int(nbr_idx.numel()),
        "cand_mean": cnt.mean().item(),
        "cand_max": cnt.max().item(),
        "kmax": int(grid.max_occupancy),
        "grid_ms": bench(grid_build, iters),
        "fwd_ms": bench(fwd, iters),
        "bwd_ms": bench(bwd, iters),
        "fwdbwd_ms": bench(fwdbwd, iters),
        "pipeline_ms": bench(pipeline, iters),
        "public_pipeline_ms": bench(public_pipeline, max(iters // 4, 5)),
        **time_fwd_kernels(q, k, v, geo, iters),
        **time_bwd_kernels(q, k, v, geo, iters),
    }
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        pipeline()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        pipeline()
    r["pipeline_graph_ms"] = bench(graph.replay, iters)
    if n <= 100_000:
        qs, ks, vs = (
            x.transpose(0, 1).unsqueeze(0).detach().requires_grad_(True) for x in (q, k, v)
        )
        gos = go.transpose(0, 1).unsqueeze(0)

        def sdpa():
            o = F.scaled_dot_product_attention(qs, ks, vs)
            torch.autograd.grad(o, (qs, ks, vs), gos)

        r["sdpa_fwdbwd_ms"] = bench(sdpa, max(iters // 4, 5))
        r["ratio_pipeline_vs_sdpa"] = r["pipeline_ms"] / r["sdpa_fwdbwd_ms"]
        r["ratio_pipeline_graph_vs_sdpa"] = r["pipeline_graph_ms"] / r["sdpa_fwdbwd_ms"]
        r["ratio_fwdbwd_vs_sdpa"] = r["fwdbwd_ms"] / r["sdpa_fwdbwd_ms"]
    return r


def main() -> None:
    """Time every config of CUDA_TIMING_CONFIGS into $OUT/timing_cuda.json."""
    dev = torch.device("cuda")
    res: dict = {"device": torch.cuda.get_device_name(), "torch": torch.__version__}
    out = os.environ.get("OUT", ".")
    configs = os.environ.get("CUDA_TIMING_CONFIGS", "paper,2x,4x,1M").split(",")
    iters_of = {"paper": 200, "2x": 100, "4x": 20, "1M": 5}
    for config in configs:
        try:
            res[config] = time_config(config, iters_of.get(config, 10), dev)
        except Exception as exc:  # keep the other configs' numbers
            res[config] = {"error": repr(exc)}
        print(config, json.dumps(res[config]), flush=True)
        with open(os.path.join(out, "timing_cuda.json"), "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
