"""Quick timings of the cuda backend kernels (CUDA events, medians) at paper, 2x, 4x and 1M.

    python benchmarks/cuda_timing.py        # writes $OUT/timing_cuda.json (or ./)

Times bin + sort, attention fwd, bwd, fwd+bwd, the whole pipeline eagerly, through the
public API, and replayed from a CUDA graph, and dense flash SDPA fwd+bwd on the same q, k, v;
and the two forward kernels side by side (``fwd_warp_ms``: lane groups per (query, head);
``fwd_tiled_ms``: block per (cell, head) on tensor cores), forced with CROSSDEPTH_OPS_CUDA_FWD,
and the two backward kernels likewise (``bwd_warp_ms``, ``bwd_tiled_ms``; CROSSDEPTH_OPS_CUDA_BWD);
below 1M also the warp kernels with the narrow lane choice (``fwd_warp_narrow_ms``,
``bwd_warp_narrow_ms``; CROSSDEPTH_OPS_CUDA_LANES=narrow, a no-op in builds without the choice),
the tiled kernels with one head per block (``fwd_tiled_h1_ms``, ``bwd_tiled_h1_ms``;
CROSSDEPTH_OPS_CUDA_TILED_HEADS=1) and with strips of 1, 2, 4, 8 and 16 cells (``fwd_tiled_s4_ms``
...; CROSSDEPTH_OPS_CUDA_TILED_STRIP), and in sorted space (``*_tiled_sorted_ms``,
CROSSDEPTH_OPS_CUDA_TILED_SORTED=1; with one head per block ``*_tiled_sorted_h1_ms``), and
with the warps per block forced (the tiled forward takes 8, or 4 where its strips are one
cell, and the backward 4 by default): the forward with four (``fwd_tiled_w4_ms``;
CROSSDEPTH_OPS_CUDA_TILED_WARPS=4), both with eight (``*_tiled_w8_ms``, their own automatic
layout), and with eight and strips of 2 and 4 cells (``*_tiled_w8_s2_ms``,
``*_tiled_w8_s4_ms``; CROSSDEPTH_OPS_CUDA_TILED_WARPS=8), and the tiled kernels with their staging
pipelined (``*_tiled_pipe_ms``, with G = 4 forced ``*_tiled_pipe_h4_ms``, the forward with
W = 4 forced ``fwd_tiled_pipe_w4_ms``; CROSSDEPTH_OPS_CUDA_TILED_PIPE=1) and with none
(``*_tiled_plain_ms``; =0: the default pipelines the backward and the forward where S = 1).
CUDA_TIMING_CONFIGS and CUDA_TIMING_VARIANTS pick subsets.
At 1M only the attention kernels are timed. The JSON is rewritten after every config.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F

import crossdepth_ops as cdo
from crossdepth_ops.backends import cuda as kernels
from crossdepth_ops.rigs import make_rig

N_THETA, N_H, WINDOW, HEADS, DIM = 360, 128, 5, 8, 48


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


# Kernel variants timed side by side: name -> environment. "warp_narrow" is the warp kernel
# with the narrow lane choice (CROSSDEPTH_OPS_CUDA_LANES=narrow; the same as "warp" in builds
# without the wide lane groups); "tiled_h1" the tiled kernels with one head per block
# (CROSSDEPTH_OPS_CUDA_TILED_HEADS=1, the block layout before change 6), "tiled_h2" with two
# (the 1M forward's G before change 17).
# "tiled_s<S>" the tiled kernels with strips of S cells (CROSSDEPTH_OPS_CUDA_TILED_STRIP=S;
# "tiled" is the automatic width); "tiled_w4" / "tiled_w8*" with four / eight warps per block
# (CROSSDEPTH_OPS_CUDA_TILED_WARPS; "tiled_w4" only in the forward, where it can differ from
# "tiled": ONLY_IN); "tiled_pipe*" the tiled kernels with their staging pipelined
# everywhere (CROSSDEPTH_OPS_CUDA_TILED_PIPE=1: their own layouts, G = 4 forced, and W = 4
# forced in the forward only, the backward's default), "tiled_plain" nowhere (=0; by default
# the backward passes and the forward where S = 1 pipeline it; "tiled_plain_s8" with S = 8).
# CUDA_TIMING_VARIANTS (comma-separated names) times a subset; "warp" and "tiled" always run
# (the relative differences compare them).
ALL_VARIANTS = {
    "warp": {},
    "warp_narrow": {"CROSSDEPTH_OPS_CUDA_LANES": "narrow"},
    "tiled": {},
    "tiled_h1": {"CROSSDEPTH_OPS_CUDA_TILED_HEADS": "1"},
    "tiled_h2": {"CROSSDEPTH_OPS_CUDA_TILED_HEADS": "2"},
    **{f"tiled_s{s}": {"CROSSDEPTH_OPS_CUDA_TILED_STRIP": str(s)} for s in (1, 2, 4, 8, 16)},
    "tiled_sorted": {"CROSSDEPTH_OPS_CUDA_TILED_SORTED": "1"},
    "tiled_sorted_h1": {"CROSSDEPTH_OPS_CUDA_TILED_SORTED": "1",
                        "CROSSDEPTH_OPS_CUDA_TILED_HEADS": "1"},
    "tiled_w4": {"CROSSDEPTH_OPS_CUDA_TILED_WARPS": "4"},
    "tiled_w8": {"CROSSDEPTH_OPS_CUDA_TILED_WARPS": "8"},
    **{f"tiled_w8_s{s}": {"CROSSDEPTH_OPS_CUDA_TILED_WARPS": "8",
                          "CROSSDEPTH_OPS_CUDA_TILED_STRIP": str(s)} for s in (2, 4)},
    "tiled_plain": {"CROSSDEPTH_OPS_CUDA_TILED_PIPE": "0"},
    "tiled_plain_s8": {"CROSSDEPTH_OPS_CUDA_TILED_PIPE": "0",
                       "CROSSDEPTH_OPS_CUDA_TILED_STRIP": "8"},
    "tiled_pipe": {"CROSSDEPTH_OPS_CUDA_TILED_PIPE": "1"},
    "tiled_pipe_h4": {"CROSSDEPTH_OPS_CUDA_TILED_PIPE": "1",
                      "CROSSDEPTH_OPS_CUDA_TILED_HEADS": "4"},
    "tiled_pipe_w4": {"CROSSDEPTH_OPS_CUDA_TILED_PIPE": "1",
                      "CROSSDEPTH_OPS_CUDA_TILED_WARPS": "4"},
}
ONLY_IN = {"tiled_w4": "fwd", "tiled_pipe_w4": "fwd"}
_chosen = os.environ.get("CUDA_TIMING_VARIANTS")
VARIANTS = {
    name: env for name, env in ALL_VARIANTS.items()
    if _chosen is None or name in ("warp", "tiled") or name in _chosen.split(",")
}


def _timed_in(name: str, pass_: str, narrow: bool) -> bool:
    """Whether variant `name` is timed in `pass_` ("fwd" or "bwd"): warp_narrow only with
    `narrow`, the ONLY_IN variants only in their pass."""
    return (name != "warp_narrow" or narrow) and ONLY_IN.get(name, pass_) == pass_


@contextlib.contextmanager
def env_set(env: dict[str, str]) -> Iterator[None]:
    """The environment variables `env` set inside the block, restored after."""
    old = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for key, val in old.items():
            if val is None:
                del os.environ[key]
            else:
                os.environ[key] = val


def time_fwd_kernels(q, k, v, geo, iters: int, narrow: bool = True) -> dict:
    """Median ms of the forward kernel variants (VARIANTS; warp_narrow only with `narrow`)
    on the same inputs, and the tiled kernel's relative difference to the warp kernel's."""
    r = {}
    outs = {}
    for name, env in VARIANTS.items():
        if not _timed_in(name, "fwd", narrow):
            continue
        algo = name.split("_")[0]
        with env_set({"CROSSDEPTH_OPS_CUDA_FWD": algo, **env}):
            outs[name] = kernels.windowed_attention_fwd(q, k, v, *geo)[0]
            r[f"fwd_{name}_ms"] = bench(lambda: kernels.windowed_attention_fwd(q, k, v, *geo),
                                        iters)
    d = (outs["tiled"].float() - outs["warp"].float()).norm() / outs["warp"].float().norm()
    r["fwd_tiled_vs_warp_rel_diff"] = d.item()
    return r


def time_bwd_kernels(q, k, v, geo, iters: int, narrow: bool = True) -> dict:
    """Median ms of the backward kernel variants (VARIANTS, as time_fwd_kernels; the tiled one
    is opt-in) on the same inputs, and the largest relative difference of dq, dk, dv between
    the tiled and the warp kernel."""
    out, lse = kernels.windowed_attention_fwd(q, k, v, *geo)
    go = torch.randn_like(q)
    r, grads = {}, {}
    for name, env in VARIANTS.items():
        if not _timed_in(name, "bwd", narrow):
            continue
        algo = name.split("_")[0]
        with env_set({"CROSSDEPTH_OPS_CUDA_BWD": algo, **env}):
            grads[name] = kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo)
            r[f"bwd_{name}_ms"] = bench(
                lambda: kernels.windowed_attention_bwd(go, q, k, v, out, lse, *geo), iters
            )
    r["bwd_tiled_vs_warp_rel_diff"] = max(
        ((t.float() - w.float()).norm() / w.float().norm()).item()
        for t, w in zip(grads["tiled"], grads["warp"], strict=True)
    )
    return r


def time_config(config: str, iters: int, dev: torch.device) -> dict:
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
        r = {"T": n, "kmax": int(grid.max_occupancy),
             **time_fwd_kernels(q, k, v, geo, iters, narrow=False)}
        r |= time_bwd_kernels(q, k, v, geo, iters, narrow=False)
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
