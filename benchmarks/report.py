"""The comparison report: crossdepth_ops against dense SDPA, masked SDPA, FlexAttention and
the padded gather, on the docs/spec.md rigs, forward and forward+backward, every exact method
checked against a float64 reference.

    python -m benchmarks.report [--device cuda|cpu] [--configs paper,2x,4x,1M,paper_b4]
                                [--dtype bf16|fp32] [--out DIR] [--save [DIR]] [--quick]
                                [--from-json A.json [B.json ...]]

Writes OUT/<card>/report.json, report.md and two plots (time.png, memory.png) under the
ignored benchmarks/out/ and prints the table and the headline. ``--save`` also writes them
into benchmarks/results/<card>/, replacing that card's committed report (the explicit step of
committing a result). ``--from-json`` re-renders (and merges) earlier results without running
anything, so a long GPU run can be split over several invocations. Exits 1 when the
exactness check fails: an exact method errored or differs from the reference beyond its
dtype's tolerance. See docs/benchmarks.md for what each method is.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks import summary
from benchmarks.inputs import (
    CONFIG_NAMES,
    DTYPES,
    HEAD_DIM,
    HEADS,
    SEAM_YAW_DEG,
    dtype_name,
    parse_config,
    parse_dtype,
)
from benchmarks.measure import (
    backend_status,
    machine_info,
    measure_copy_bandwidth,
    measure_matmul_rate,
)
from benchmarks.render import card_folder, markdown_table, merge_results, write_outputs
from benchmarks.runner import Runner

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "out"
RESULTS = ROOT / "benchmarks" / "results"
# rewritten after every row, removed when the run finishes (a run stopped from outside
# leaves it: python -m benchmarks.report --from-json OUT/report_partial.json renders it)
PARTIAL_NAME = "report_partial.json"
CPU_CONFIGS = ("paper", "2x", "paper_b4")


# --------------------------------------------------------------------------- arguments


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cuda", "cpu"), default=None,
                   help="default: cuda when available, else cpu")
    p.add_argument("--configs", default=None,
                   help=f"comma-separated, from {','.join(CONFIG_NAMES)}; default: all on "
                        f"CUDA, {','.join(CPU_CONFIGS)} on CPU (paper only with --quick)")
    p.add_argument("--dtype", choices=sorted(DTYPES), default=None,
                   help="default: bf16 on CUDA, fp32 on CPU")
    p.add_argument("--out", type=Path, default=OUT,
                   help="output directory: the report goes to OUT/<card>/ (default: "
                        "benchmarks/out, ignored by git)")
    p.add_argument("--save", type=Path, nargs="?", const=RESULTS, default=None,
                   metavar="DIR",
                   help="also write the report into DIR/<card>/ (default DIR: "
                        "benchmarks/results, the committed results), replacing that card's "
                        "previous report")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls per row, median reported (default: 10 CUDA, 5 CPU)")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed calls first, at least 1 (default: 3 CUDA, 2 CPU)")
    p.add_argument("--max-call-s", type=float, default=None,
                   help="skip a row whose extrapolated time per call exceeds this "
                        "(default: 60 CUDA, 10 CPU)")
    p.add_argument("--max-row-s", type=float, default=None,
                   help="fewer timed calls where they would take longer than this in all "
                        "(default: 30 CUDA, 20 CPU)")
    p.add_argument("--min-time-s", type=float, default=None,
                   help="more timed calls (up to 200) where --repeats of them would take less "
                        "than this in all (default: 0.1 CUDA, 0.25 CPU)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="start no new row after this many seconds (the rest are written as "
                        "skipped), so a time-limited run still writes its results")
    p.add_argument("--methods", default=None,
                   help="comma-separated subset of method names (default: all)")
    p.add_argument("--quick", action="store_true",
                   help="paper config only (unless --configs), fewer repeats")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the rigs, of q, k, v and of the reference's token sample")
    p.add_argument("--from-json", type=Path, nargs="+", default=None,
                   help="render (and merge) these results files instead of running")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    return p.parse_args(argv)


def resolve_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Device, dtype, configs and repeat counts after applying the device's defaults."""
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch reports no CUDA device "
                         f"(torch {torch.__version__}, built with CUDA {torch.version.cuda})")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    on_cuda = device.type == "cuda"
    dtype = parse_dtype(args.dtype or ("bf16" if on_cuda else "fp32"))
    if args.configs:
        configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    elif args.quick:
        configs = ["paper"]
    else:
        configs = list(CONFIG_NAMES if on_cuda else CPU_CONFIGS)
    for c in configs:
        try:
            parse_config(c)
        except ValueError as exc:
            raise SystemExit(f"--configs: {exc}") from None
    repeats = args.repeats if args.repeats is not None else (
        (5 if on_cuda else 1) if args.quick else (10 if on_cuda else 5))
    warmup = args.warmup if args.warmup is not None else (
        3 if on_cuda else (1 if args.quick else 2))
    if repeats < 1 or warmup < 1:
        raise SystemExit(f"--repeats and --warmup must be >= 1, got {repeats} and {warmup}")
    return {
        "device": device,
        "dtype": dtype,
        "configs": configs,
        "repeats": repeats,
        "warmup": warmup,
        "max_call_s": args.max_call_s or (60.0 if on_cuda else 10.0),
        "max_row_s": args.max_row_s or (30.0 if on_cuda else 20.0),
        "min_time_s": (args.min_time_s if args.min_time_s is not None
                       else (0.1 if on_cuda else 0.25)),
        "methods": [m.strip() for m in args.methods.split(",")] if args.methods else None,
        "budget_s": args.budget_s,
    }


# --------------------------------------------------------------------------- running


def measure_machine(device: torch.device, dtype: torch.dtype) -> dict[str, Any]:
    """Copy bandwidth and matmul rate of this device (for the floors)."""
    mm_dtype = dtype if device.type == "cuda" else torch.float32
    n = 8192 if device.type == "cuda" else 2048
    return {
        "copy_bandwidth_Bps": measure_copy_bandwidth(device),
        "matmul_flops": measure_matmul_rate(device, mm_dtype, n),
        "matmul_desc": f"{n}^3 {dtype_name(mm_dtype)} matmul",
    }


def run_report(args: argparse.Namespace) -> dict[str, Any]:
    """Run every row; returns {"meta": ..., "rows": [...]} (before ``finish``)."""
    settings = resolve_settings(args)
    device, dtype = settings["device"], settings["dtype"]
    started = time.perf_counter()
    meta: dict[str, Any] = {
        **machine_info(device),
        "date": dt.datetime.now().strftime("%Y-%m-%d-%H%M%S"),
        "command": "python -m benchmarks.report " + " ".join(args.argv),
        "dtype": dtype_name(dtype),
        "configs": settings["configs"],
        "repeats": settings["repeats"],
        "warmup": settings["warmup"],
        "max_call_s": settings["max_call_s"],
        "max_row_s": settings["max_row_s"],
        "min_time_s": settings["min_time_s"],
        "heads": HEADS,
        "head_dim": HEAD_DIM,
        "seed": args.seed,
        "yaw_offset_deg": SEAM_YAW_DEG,
        "backends": backend_status(device),
    }
    meta |= measure_machine(device, dtype)
    partial = args.out / PARTIAL_NAME
    args.out.mkdir(parents=True, exist_ok=True)

    def checks(runner: Runner) -> dict[str, Any]:
        return {"unavailable": runner.unavailable, "references": runner.references,
                "neighbor_checks": runner.neighbor_checks}

    def write_partial(runner: Runner) -> None:
        # what a run stopped from outside (a time limit) leaves: render it with --from-json
        meta_now = meta | checks(runner) | {"partial": True,
                                             "wall_s": time.perf_counter() - started}
        tmp = partial.with_suffix(".tmp")
        tmp.write_text(json.dumps({"meta": meta_now, "rows": runner.rows}, default=str))
        tmp.replace(partial)

    runner = Runner(settings, args.seed, progress=not args.no_progress, on_row=write_partial)
    runner.run()
    meta |= checks(runner)
    meta["wall_s"] = time.perf_counter() - started
    return {"meta": meta, "rows": runner.rows}


def finish(result: dict[str, Any]) -> None:
    """Add the derived numbers, the exactness verdict and the headline to ``result``."""
    rows, meta = result["rows"], result["meta"]
    meta.pop("partial", None)
    summary.add_ratios(rows)
    summary.add_check_flags(rows)
    summary.add_floors(rows, meta)
    meta["exactness"] = summary.exactness(rows, meta)
    result["headline"] = summary.headline(rows, meta)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else argv
    result = merge_results(args.from_json) if args.from_json else run_report(args)
    finish(result)
    folder = card_folder(result["meta"])
    paths = write_outputs(result, args.out / folder)
    if not args.from_json:
        (args.out / PARTIAL_NAME).unlink(missing_ok=True)
    print(markdown_table(result["rows"]))
    print()
    for name, reason in result["meta"].get("unavailable", {}).items():
        print(f"{name}: not available: {reason}")
    print("\n".join(result["headline"]))
    wall = result["meta"].get("wall_s")
    print(f"\nwrote {paths['md'].parent}/ ({', '.join(p.name for p in paths.values())})"
          + (f" in {wall:.0f} s" if wall and not args.from_json else ""))
    if args.save is not None:
        saved = write_outputs(result, args.save / folder)
        print(f"saved {saved['md'].parent}/")
    return 1 if result["meta"]["exactness"]["verdict"] == "FAILED" else 0


if __name__ == "__main__":
    raise SystemExit(main())
