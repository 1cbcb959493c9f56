"""Peak GPU memory of CrossDepthNet: one training step and one inference, 6 x 384 x 640, ViT-S.

Compares against the paper's table (peak allocated, one frame of 6 images at 384 x 640):
CrossDepth 8.1 GB train / 1.0 GB inference, CylinderDepth 8.0 / 0.7, SurroundDepth
12.6 / 1.4, VFDepth 11.0 / 3.3. The goal is to stay below the paper's own CrossDepth figures.

Run from the repository root:
    python -m benchmarks.bench_model_memory --out benchmarks/out/model_memory.json

A card's committed result is benchmarks/results/<card>/model_memory.json (the card folders of
``python -m benchmarks.report --save``).

Train step: AdamW, an L1 loss on the final depth, forward + backward + optimiser step,
measured on the second step (the optimiser state exists by then). Inference: eval mode under
``torch.inference_mode``. Peak = ``torch.cuda.max_memory_allocated`` after a reset: weights,
optimiser state, activations and workspace, everything the caching allocator handed out.
Precisions: fp32, and bf16 autocast (the attention then runs in bf16 on the fused backend).
Without CUDA the benchmark prints why and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from typing import Any

import torch

from benchmarks.inputs import window_stats
from benchmarks.measure import machine_info
from crossdepth_ops.models import CrossDepthNet
from crossdepth_ops.ops.registry import resolve_backend
from crossdepth_ops.rigs import make_rig

PAPER_GB = {  # method -> (train, inference), as printed in the paper
    "CrossDepth (paper)": (8.1, 1.0),
    "CylinderDepth (paper)": (8.0, 0.7),
    "SurroundDepth (paper)": (12.6, 1.4),
    "VFDepth (paper)": (11.0, 3.3),
}
GB = 1e9


def _autocast(precision: str) -> contextlib.AbstractContextManager:
    if precision == "bf16":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def measure(args: argparse.Namespace, precision: str) -> dict[str, Any]:
    """Peak bytes and time of a train step and an inference for one precision."""
    device = torch.device("cuda")
    rig = make_rig("paper", n_frames=args.batch, layout=args.layout, device=device)
    if rig.image_size != (384, 640):
        raise RuntimeError(f"the paper rig should give 384 x 640 images, got {rig.image_size}")
    n = rig.n_cameras
    images = torch.rand(args.batch, n, 3, 384, 640, device=device)
    target = torch.rand(args.batch, n, 1, 384, 640, device=device) * 50.0 + 1.0
    torch.manual_seed(0)
    net = CrossDepthNet(
        "vit_s16",
        max_depth=args.max_depth,
        lora_rank=args.lora_rank,
        freeze_encoder=args.freeze_encoder,
        backend=args.backend,
    ).to(device)
    trainable = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=1e-4)

    def train_step(net: CrossDepthNet, opt: torch.optim.Optimizer) -> None:
        with _autocast(precision):
            depth = net(images, rig.intrinsics, rig.cam_to_ego)
            loss = (depth.float() - target).abs().mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    net.train()
    train_step(net, opt)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    train_step(net, opt)
    torch.cuda.synchronize()
    train_ms = (time.perf_counter() - start) * 1e3
    train_peak = torch.cuda.max_memory_allocated()

    opt.zero_grad(set_to_none=True)
    del opt
    net.eval()
    with torch.inference_mode(), _autocast(precision):
        out = net(images, rig.intrinsics, rig.cam_to_ego, return_all=True)
        stats = window_stats(out.grid).as_dict()
        del out
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        net(images, rig.intrinsics, rig.cam_to_ego)
        torch.cuda.synchronize()
        infer_ms = (time.perf_counter() - start) * 1e3
        infer_peak = torch.cuda.max_memory_allocated()
    n_params = sum(p.numel() for p in net.parameters())
    del net
    torch.cuda.empty_cache()
    return {
        "precision": precision,
        "train_peak_bytes": train_peak,
        "inference_peak_bytes": infer_peak,
        "train_step_ms": train_ms,
        "inference_ms": infer_ms,
        "parameters": n_params,
        "trainable_parameters": sum(p.numel() for p in trainable),
        "window": stats,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the results as JSON to this path")
    parser.add_argument("--backend", default="auto", help="crossdepth_ops backend")
    parser.add_argument("--precision", choices=("fp32", "bf16", "both"), default="both")
    parser.add_argument("--batch", type=int, default=1, help="frames of 6 images")
    parser.add_argument("--layout", default="ddad", choices=("ddad", "nuscenes"))
    parser.add_argument("--max-depth", type=float, default=200.0)
    parser.add_argument("--lora-rank", type=int, default=0)
    parser.add_argument("--freeze-encoder", action="store_true")
    args = parser.parse_args(argv)

    if not torch.cuda.is_available():
        print("bench_model_memory: skipped, CUDA is not available")
        if args.out:
            with open(args.out, "w") as fh:
                json.dump({"skipped": "CUDA is not available"}, fh, indent=2)
        return 0
    device = torch.device("cuda")
    backend = resolve_backend(args.backend, device)
    precisions = ("fp32", "bf16") if args.precision == "both" else (args.precision,)
    rows = [measure(args, p) for p in precisions]

    print(
        f"CrossDepthNet ViT-S/16, {args.batch} x 6 x 384 x 640, backend {backend}, "
        f"{torch.cuda.get_device_name(device)}; peak allocated memory, GB = 1e9 bytes"
    )
    print(f"{'method':<34}{'train GB':>10}{'infer GB':>10}{'train ms':>10}{'infer ms':>10}")
    for r in rows:
        name = f"CrossDepthNet (ours, {r['precision']})"
        print(
            f"{name:<34}{r['train_peak_bytes'] / GB:>10.2f}{r['inference_peak_bytes'] / GB:>10.2f}"
            f"{r['train_step_ms']:>10.1f}{r['inference_ms']:>10.1f}"
        )
    for name, (train, infer) in PAPER_GB.items():
        print(f"{name:<34}{train:>10.1f}{infer:>10.1f}{'-':>10}{'-':>10}")
    w = rows[0]["window"]
    print(
        f"grid: T={w['n_tokens']}, pairs={w['pairs']}, candidates/query mean "
        f"{w['mean_candidates']:.2f} max {w['max_candidates']}, K_max={w['k_max']}"
    )
    if args.out:
        result = {
            "config": vars(args),
            "backend": backend,
            "machine": machine_info(device),
            "results": rows,
            "paper_gb": {k: {"train": v[0], "inference": v[1]} for k, v in PAPER_GB.items()},
        }
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
