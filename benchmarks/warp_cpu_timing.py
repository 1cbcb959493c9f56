"""CPU timing of the Warp pipeline against dense SDPA and the torch reference.

Run as ``python -m benchmarks.warp_cpu_timing [--configs paper 2x] [--repeats 11]``. For each
rig config (``crossdepth_ops.rigs.make_rig``, one frame, fp32, H = 8, C = 48, random q/k/v)
it times, side by side in one process, on the same q, k, v:

- dense ``F.scaled_dot_product_attention`` fwd+bwd over all T tokens (the speed reference);
- the torch reference pipeline: ``build_grid`` + ``windowed_attention`` fwd+bwd;
- the Warp pipeline: bin+sort (``build_grid``), attention fwd, attention fwd+bwd, and the
  whole pipeline (bin+sort + fwd+bwd);

and prints medians of the repeats (the methods take turns within each repeat, so a load spike
on a shared machine hits all of them alike) and the ratio of the Warp pipeline to the goal,
1/100 of dense SDPA fwd+bwd (ratio <= 1 meets it). Backward passes use ``torch.autograd.grad``
with a fixed random upstream gradient (no gradient accumulation into ``.grad``).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

import crossdepth_ops as cdo
from crossdepth_ops.ops.registry import resolve_backend
from crossdepth_ops.rigs import CONFIGS, make_rig

HEADS = 8
HEAD_DIM = 48
GOAL_FRACTION = 1 / 100
"""The Warp pipeline's goal: at most this fraction of dense SDPA fwd+bwd."""


def _dense_fwd_bwd(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, grad: torch.Tensor) -> None:
    """Dense SDPA over all T tokens, fwd+bwd; q, k, v, grad (T, H, C) as (1, H, T, C) views."""
    out = F.scaled_dot_product_attention(*(t.transpose(0, 1)[None] for t in (q, k, v)))
    torch.autograd.grad(out, (q, k, v), grad.transpose(0, 1)[None])


def _pipeline(
    backend: str,
    packed: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    grad: torch.Tensor,
) -> dict[str, Callable[[], object]]:
    """The timed steps of one backend's pipeline (all on the same q, k, v, grad (T, H, C))."""
    points, image_id, frame_id = packed

    def grid() -> cdo.CylinderGrid:
        return cdo.build_grid(points, image_id, frame_id=frame_id, n_frames=1, backend=backend)

    fixed = grid()

    def fwd() -> None:
        with torch.no_grad():
            cdo.windowed_attention(q, k, v, fixed, backend=backend)

    def fwd_bwd(g: cdo.CylinderGrid = fixed) -> None:
        out = cdo.windowed_attention(q, k, v, g, backend=backend)
        torch.autograd.grad(out, (q, k, v), grad)

    return {"bin+sort": grid, "fwd": fwd, "fwd+bwd": fwd_bwd, "whole": lambda: fwd_bwd(grid())}


def time_config(config: str, repeats: int, dense_repeats: int) -> dict[str, tuple[float, float]]:
    """Median seconds and median minor page faults of every timed step at one rig config, keyed
    "method step"."""
    packed = make_rig(config, n_frames=1, seed=0).packed()
    n_tokens = packed[0].shape[0]
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(n_tokens, HEADS, HEAD_DIM, generator=g).requires_grad_() for _ in range(3)
    )
    grad = torch.randn(n_tokens, HEADS, HEAD_DIM, generator=g)
    steps: dict[str, tuple[Callable[[], object], int]] = {
        "dense SDPA fwd+bwd": (lambda: _dense_fwd_bwd(q, k, v, grad), dense_repeats)
    }
    torch_steps = _pipeline("torch", packed, q, k, v, grad)
    steps["torch whole"] = (torch_steps["whole"], repeats)
    for name, step in _pipeline("warp", packed, q, k, v, grad).items():
        steps[f"warp {name}"] = (step, repeats)
    times: dict[str, list[float]] = {name: [] for name in steps}
    faults: dict[str, list[int]] = {name: [] for name in steps}
    for step, _ in steps.values():
        step()  # warm-up: compiles / loads kernels
    for i in range(repeats):
        for name, (step, n) in steps.items():
            if i < n:
                faults_before = _minor_faults()
                start = time.perf_counter()
                step()
                times[name].append(time.perf_counter() - start)
                faults[name].append(_minor_faults() - faults_before)
    return {
        name: (statistics.median(times[name]), statistics.median(faults[name])) for name in steps
    }


def _minor_faults() -> int:
    """Minor page faults of this process so far (fresh pages of new buffers, see docs/warp.md)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["paper", "2x"], choices=list(CONFIGS))
    parser.add_argument("--repeats", type=int, default=11, help="repeats of the fast steps")
    parser.add_argument("--dense-repeats", type=int, default=3, help="repeats of dense SDPA")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.dense_repeats < 1:
        parser.error(f"repeats must be >= 1, got {args.repeats} and {args.dense_repeats}")
    cpu = torch.device("cpu")
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(
        f"CPU: {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"load average {load}; auto on the CPU picks {resolve_backend('auto', cpu)!r}"
    )
    print(f"fp32, H = {HEADS}, C = {HEAD_DIM}, one frame; medians of the repeats")
    results = {c: time_config(c, args.repeats, args.dense_repeats) for c in args.configs}
    print()
    print("| step | " + " | ".join(f"{c} [ms] | {c} page faults" for c in args.configs) + " |")
    print("|---|" + "---:|---:|" * len(args.configs))
    for name in results[args.configs[0]]:
        cells = (
            f"{results[c][name][0] * 1e3:.1f} | {results[c][name][1]:.0f}" for c in args.configs
        )
        print(f"| {name} | " + " | ".join(cells) + " |")
    goals = {c: results[c]["dense SDPA fwd+bwd"][0] * GOAL_FRACTION for c in args.configs}
    print(
        "| goal: 1/100 of dense | "
        + " | ".join(f"{goals[c] * 1e3:.1f} | " for c in args.configs)
        + " |"
    )
    ratios = (f"{results[c]['warp whole'][0] / goals[c]:.2f} | " for c in args.configs)
    print("| warp whole / goal | " + " | ".join(ratios) + " |")


if __name__ == "__main__":
    main()
