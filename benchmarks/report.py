"""The comparison report: crossdepth_ops against dense SDPA, masked SDPA, FlexAttention and
the padded gather, on the SPEC.md rigs, forward and forward+backward.

    python -m benchmarks.report [--device cuda|cpu] [--configs paper,2x,4x,1M,paper_b4]
                                [--dtype bf16|fp32] [--out DIR] [--repeats N] [--quick]
                                [--update-docs] [--from-json A.json [B.json ...]]

Writes DIR/report_<device>_<card>_<date>.json, a markdown table (.md) and two PNG plots
(_time.png, _memory.png), and prints the table and the headline ratios. ``--from-json``
re-renders (and merges) earlier results without running anything, so a long GPU run can be
split over several invocations (one per config). ``--update-docs`` rewrites the results
section of docs/benchmarks.md. See docs/benchmarks.md for what each method is.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import re
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch

from benchmarks import common as cm

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
DOCS_BEGIN = "<!-- results:begin (written by python -m benchmarks.report --update-docs) -->"
DOCS_END = "<!-- results:end -->"
# rewritten after every row, removed when the run finishes (a run stopped from outside
# leaves it: python -m benchmarks.report --from-json DIR/report_partial.json renders it)
PARTIAL_NAME = "report_partial.json"
CPU_CONFIGS = ("paper", "2x", "paper_b4")
# The largest relative difference (max over out, dq, dk, dv) at which two exact methods still
# agree, per input dtype: in bf16/fp16 the methods round P, the partial sums and the outputs
# differently (measured on an H100: up to 7e-3 between correct methods), in fp32 only the
# summation order differs (up to 4e-7 measured on the CPU).
EXACT_TOLERANCE = {"bf16": 5e-2, "fp16": 5e-2, "fp32": 1e-4, "fp64": 1e-9}
NEIGHBOR_CHECK_MAX_PAIRS = 50_000_000  # explicit lists beyond this would be > 400 MB


# --------------------------------------------------------------------------- arguments


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cuda", "cpu"), default=None,
                   help="default: cuda when available, else cpu")
    p.add_argument("--configs", default=None,
                   help=f"comma-separated, from {','.join(cm.CONFIG_NAMES)}; default: all on "
                        f"CUDA, {','.join(CPU_CONFIGS)} on CPU (paper only with --quick)")
    p.add_argument("--dtype", choices=sorted(cm.DTYPES), default=None,
                   help="default: bf16 on CUDA, fp32 on CPU")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results",
                   help="output directory (default: benchmarks/results)")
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
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--update-docs", action="store_true",
                   help="rewrite the results section of docs/benchmarks.md")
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
    dtype = cm.parse_dtype(args.dtype or ("bf16" if on_cuda else "fp32"))
    if args.configs:
        configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    elif args.quick:
        configs = ["paper"]
    else:
        configs = list(cm.CONFIG_NAMES if on_cuda else CPU_CONFIGS)
    for c in configs:
        try:
            cm.parse_config(c)
        except ValueError as exc:
            raise SystemExit(f"--configs: {exc}") from None
    repeats = args.repeats or ((5 if on_cuda else 1) if args.quick else (10 if on_cuda else 5))
    warmup = args.warmup or (3 if on_cuda else (1 if args.quick else 2))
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


class Runner:
    """Runs every (config, method, pass) row and collects the results."""

    def __init__(self, settings: dict[str, Any], seed: int, progress: bool,
                 on_row: Callable[[Runner], None] | None = None) -> None:
        """``on_row(runner)`` is called after every row (the report writes its partial JSON
        there); without the progress bar each row is also logged as one line."""
        self.s = settings
        self.on_row = on_row
        self.device: torch.device = settings["device"]
        self.dtype: torch.dtype = settings["dtype"]
        self.seed = seed
        self.progress = progress
        self.rows: list[dict[str, Any]] = []
        self.checks: list[dict[str, Any]] = []
        self.neighbor_checks: dict[str, str] = {}
        # (method, pass) -> (cost, seconds) of the last run, to extrapolate to bigger configs
        self.measured: dict[tuple[str, str], tuple[float, float]] = {}
        self.started = time.monotonic()
        methods = cm.methods_for(self.device)
        # the pure-torch reference first: it is the oracle the others are checked against
        methods.sort(key=lambda m: not (isinstance(m, cm.Ours) and m.backend == "torch"))
        if settings["methods"]:
            unknown = set(settings["methods"]) - {m.name for m in methods}
            if unknown:
                raise SystemExit(f"--methods: unknown {sorted(unknown)}; "
                                 f"known: {[m.name for m in methods]}")
            methods = [m for m in methods if m.name in settings["methods"]]
        self.methods = methods

    def passes(self, method: cm.Method) -> list[str]:
        keep = {"fwd", "fwd+bwd"} | ({"grid"} if method.has_prepare else set())
        return [p for p in cm.PASSES if p in keep or (p == "pipeline" and method.has_pipeline)]

    def run(self) -> None:
        from tqdm import tqdm

        configs = sorted(self.s["configs"], key=_config_size)
        total = len(configs) * sum(len(self.passes(m)) for m in self.methods)
        bar = tqdm(total=total, desc="report", unit="row", disable=not self.progress,
                   dynamic_ncols=True)
        for config in configs:
            bar.set_postfix_str(f"{config}: inputs")
            try:
                inp = cm.make_inputs(config, self.device, self.dtype, seed=self.seed)
            except Exception as exc:  # noqa: BLE001 - recorded, the other configs still run
                for method in self.methods:
                    for pass_ in self.passes(method):
                        self.rows.append(self._base_row(config, None, method, pass_)
                                         | _status("error", _describe(exc)))
                        bar.update()
                        self._row_done(self.rows[-1])
                continue
            self._check_neighbors(inp)
            self._run_config(inp, bar)
            del inp
            _free(self.device)
        bar.close()

    def _row_done(self, row: dict[str, Any]) -> None:
        if not self.progress:
            took = f" {_ms(row['time_s'])} ms" if row.get("time_s") is not None else ""
            why = f" ({_short(row['reason'], 100)})" if row.get("reason") else ""
            print(f"[{time.monotonic() - self.started:6.0f} s] {row['config']} {row['method']} "
                  f"{row['pass']}: {row['status']}{took}{why}", flush=True)
        if self.on_row is not None:
            self.on_row(self)

    def _check_neighbors(self, inp: cm.BenchInputs) -> None:
        """The window counts used for the pair statistics agree with cdo.window_neighbors."""
        import crossdepth_ops as cdo

        if inp.stats.pairs > NEIGHBOR_CHECK_MAX_PAIRS:
            self.neighbor_checks[inp.config] = "skipped (too many pairs for explicit lists)"
            return
        try:
            nbr_offsets, _ = cdo.window_neighbors(inp.grid)
            same = bool((nbr_offsets.diff() == inp.counts).all())
            self.neighbor_checks[inp.config] = "agree" if same else "MISMATCH"
        except Exception as exc:  # noqa: BLE001
            self.neighbor_checks[inp.config] = f"error: {_describe(exc)}"

    def _run_config(self, inp: cm.BenchInputs, bar: Any) -> None:
        reference: dict[str, Any] = {}
        for method in self.methods:
            passes = self.passes(method)
            skipped = method.unavailable_reason(self.device, self.dtype)
            failed: str | None = None
            state: Any = None
            too_big = False
            if skipped is None and method.has_prepare:
                # skip before allocating the state when not even its forward would fit
                need = max(method.estimate_bytes(inp, p) for p in ("grid", "fwd"))
                free = cm.available_memory(self.device)
                if need > free:
                    skipped = f"needs ~{cm.fmt_bytes(need)}, {cm.fmt_bytes(free)} available"
                    too_big = True
            if skipped is None:
                try:
                    state = method.shared_state(inp)
                except torch.OutOfMemoryError as exc:
                    failed = f"OOM while preparing: {_describe(exc)}"
                except Exception as exc:  # noqa: BLE001
                    failed = f"prepare failed: {_describe(exc)}"
            for pass_ in passes:
                bar.set_postfix_str(f"{inp.config}: {method.name} {pass_}")
                row = self._base_row(inp.config, inp, method, pass_)
                budget = self.s.get("budget_s")
                if skipped is None and budget and time.monotonic() - self.started > budget:
                    skipped = f"--budget-s {budget:g} spent before this row"
                if skipped is not None:
                    row |= _status("skipped", skipped)
                    if too_big:
                        row["est_bytes"] = method.estimate_bytes(inp, pass_)
                elif failed is not None:
                    row |= _status("error", failed)
                else:
                    row |= self._run_row(inp, method, pass_, state, reference)
                if method.note:
                    row["note"] = method.note
                self.rows.append(row)
                bar.update()
                self._row_done(row)
            del state
            _free(self.device)

    def _run_row(self, inp: cm.BenchInputs, method: cm.Method, pass_: str, state: Any,
                 reference: dict[str, Any]) -> dict[str, Any]:
        need = method.estimate_bytes(inp, pass_)
        free = cm.available_memory(self.device)
        if need > free:
            return _status("skipped", f"needs ~{cm.fmt_bytes(need)}, "
                                      f"{cm.fmt_bytes(free)} available") | {"est_bytes": need}
        cost = method.cost(inp)
        last = self.measured.get((method.name, pass_))
        if last is not None:
            estimate = last[1] * cost / max(last[0], 1.0)
            if estimate > self.s["max_call_s"]:
                return _status("skipped", f"~{estimate:.0f} s per call estimated (> "
                                          f"--max-call-s {self.s['max_call_s']:g})"
                               ) | {"est_bytes": need}
        fn = cm.run_pass(method, inp, pass_, state)
        kwargs = {"repeats": self.s["repeats"], "max_total_s": self.s["max_row_s"],
                  "min_total_s": self.s["min_time_s"]}
        try:
            if self.device.type == "cuda":
                # warm-up first: compilation and autotuning must not count as peak memory
                timing = cm.time_callable(fn, self.device, warmup=self.s["warmup"], **kwargs)
                peak, outputs = cm.measure_peak_extra(fn, self.device)
            else:
                # nothing compiles on CPU: the first call is the memory pass and the warm-up
                start = time.perf_counter()
                peak, outputs = cm.measure_peak_extra(fn, self.device)
                timing = cm.time_callable(fn, self.device, warmup=self.s["warmup"] - 1,
                                          first_call=time.perf_counter() - start, **kwargs)
        except torch.OutOfMemoryError as exc:
            return _status("oom", _describe(exc)) | {"est_bytes": need}
        except Exception as exc:  # noqa: BLE001 - a failing method must not end the report
            return _status("error", _describe(exc)) | {"est_bytes": need}
        self.measured[(method.name, pass_)] = (cost, timing.median)
        row = _status("ok", "") | {
            "time_s": timing.median, "time_max_s": timing.maximum, "times_s": timing.times,
            "first_call_s": timing.first_call, "peak_bytes": peak, "est_bytes": need,
        }
        if method.exact and pass_ in ("fwd", "fwd+bwd"):
            row |= self._check(inp, method, pass_, outputs, reference)
        del outputs
        return row

    def _check(self, inp: cm.BenchInputs, method: cm.Method, pass_: str, outputs: Any,
               reference: dict[str, Any]) -> dict[str, Any]:
        """Relative difference of out (and dq, dk, dv) to the first exact method that ran."""
        tensors = (outputs,) if pass_ == "fwd" else tuple(outputs)
        if pass_ not in reference:
            reference[pass_] = (method.name, tuple(t.detach() for t in tensors))
            return {"check_ref": method.name, "max_rel_diff": 0.0}
        ref_name, ref = reference[pass_]
        try:
            diffs = [cm.rel_diff(a, b) for a, b in zip(tensors, ref, strict=True)]
        except Exception as exc:  # noqa: BLE001
            return {"check_ref": ref_name, "check_error": _describe(exc)}
        names = ("out",) if pass_ == "fwd" else ("out", "dq", "dk", "dv")
        self.checks.append({"config": inp.config, "method": method.name, "pass": pass_,
                            "reference": ref_name, **dict(zip(names, diffs, strict=True))})
        return {"check_ref": ref_name, "max_rel_diff": max(diffs)}

    def _base_row(self, config: str, inp: cm.BenchInputs | None, method: cm.Method,
                  pass_: str) -> dict[str, Any]:
        stats = inp.stats.as_dict() if inp is not None else {}
        return {"config": config, "n_frames": cm.parse_config(config)[1], **stats,
                "method": method.name, "exact": method.exact, "pass": pass_,
                "dtype": cm.dtype_name(self.dtype)}


def _status(status: str, reason: str) -> dict[str, Any]:
    return {"status": status, "reason": reason}


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}"


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def _config_size(config: str) -> int:
    from crossdepth_ops import rigs

    base, frames = cm.parse_config(config)
    hp, wp = rigs.CONFIGS[base]
    return hp * wp * frames


# --------------------------------------------------------------------------- derived numbers


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """Speed-ups (baseline time / row time, > 1 = faster than the baseline) against dense
    flash SDPA and exact Flex. "pipeline" rows (prepare + fwd+bwd) compare with dense
    fwd+bwd (dense has nothing to prepare) and with Flex's create_block_mask + fwd+bwd."""
    times = {(r["config"], r["method"], r["pass"]): r["time_s"]
             for r in rows if r.get("status") == "ok"}
    for r in rows:
        if r.get("status") != "ok":
            continue
        dense_pass = {"fwd": "fwd", "fwd+bwd": "fwd+bwd", "pipeline": "fwd+bwd"}.get(r["pass"])
        dense_row = _best(rows, r["config"], dense_pass, DENSE_PREFIX) if dense_pass else None
        dense = dense_row["time_s"] if dense_row else None
        flex = times.get((r["config"], "flex_exact", r["pass"]))
        r["speedup_vs_dense"] = dense / r["time_s"] if dense else None
        r["speedup_vs_flex"] = flex / r["time_s"] if flex else None


# The dense SDPA rows (flash-pinned sdpa_dense, PyTorch's own choice sdpa_dense_auto): the
# ratios take the faster of them, _best(rows, config, pass_, DENSE_PREFIX).
DENSE_PREFIX = "sdpa_dense"


def _tolerance(dtype: str) -> float:
    return EXACT_TOLERANCE.get(dtype, 1e-4)


def add_check_flags(rows: list[dict[str, Any]]) -> None:
    """``check_ok`` on every checked row: its difference to the reference method is within
    EXACT_TOLERANCE of its dtype (a wrong "exact" method cannot win unnoticed)."""
    for r in rows:
        diff = r.get("max_rel_diff")
        if (r.get("status") == "ok" and isinstance(diff, (int, float))
                and r.get("check_ref") not in (None, r["method"])):
            r["check_ok"] = bool(diff <= _tolerance(r["dtype"]))


def add_floors(rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    """For exact forward rows: the bytes floor (read q, k, v and write out once at the
    measured copy bandwidth), the arithmetic floor (pairs * H * C * 4 flops at the measured
    matmul rate) and the achieved GB/s and TFLOP/s."""
    bandwidth, rate = meta.get("copy_bandwidth_Bps"), meta.get("matmul_flops")
    for r in rows:
        if r.get("status") != "ok" or r["pass"] != "fwd" or not r["exact"]:
            continue
        elt = torch.empty((), dtype=cm.parse_dtype(r["dtype"])).element_size()
        nbytes = 4 * r["n_tokens"] * meta["heads"] * meta["head_dim"] * elt
        flops = 4 * r["pairs"] * meta["heads"] * meta["head_dim"]
        r["floor_bytes_s"] = nbytes / bandwidth if bandwidth else None
        r["floor_flops_s"] = flops / rate if rate else None
        r["achieved_GBps"] = nbytes / r["time_s"] / 1e9
        r["achieved_TFLOPs"] = flops / r["time_s"] / 1e12


def _ms(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    ms = seconds * 1e3
    return f"{ms:.3g}" if ms < 100 else f"{ms:,.0f}"


def _best(rows: list[dict[str, Any]], config: str, pass_: str, prefix: str = "ours["
          ) -> dict[str, Any] | None:
    found = [r for r in rows if r["config"] == config and r["pass"] == pass_
             and r["method"].startswith(prefix) and r.get("status") == "ok"]
    return min(found, key=lambda r: r["time_s"]) if found else None


def _find(rows: list[dict[str, Any]], config: str, method: str, pass_: str
          ) -> dict[str, Any] | None:
    return next((r for r in rows if r["config"] == config and r["method"] == method
                 and r["pass"] == pass_ and r.get("status") == "ok"), None)


def headline(rows: list[dict[str, Any]], meta: dict[str, Any]) -> list[str]:
    """The headline ratios, one line each."""
    lines = [f"Headline ({meta.get('dtype')}, {meta.get('card')}):"]
    def dense_name(row: dict[str, Any] | None) -> str:
        if row is not None and row["method"] == "sdpa_dense_auto":
            return "dense SDPA (PyTorch's kernel choice, faster than flash here)"
        return "dense flash SDPA" if meta.get("device") == "cuda" else "dense SDPA"

    def ratio(a: dict[str, Any] | None, b: dict[str, Any] | None) -> str:
        return f"{b['time_s'] / a['time_s']:.2f}x" if a and b else "n/a"

    pipe = _best(rows, "paper", "pipeline")
    dense = _best(rows, "paper", "fwd+bwd", DENSE_PREFIX)
    flex = _find(rows, "paper", "flex_exact", "pipeline")
    if pipe:
        lines.append(
            f"  paper, pipeline (bin + sort + attention fwd+bwd), {pipe['method']} "
            f"{_ms(pipe['time_s'])} ms: {ratio(pipe, dense)} vs {dense_name(dense)} fwd+bwd "
            f"({_ms(dense['time_s']) if dense else 'n/a'} ms), {ratio(pipe, flex)} vs exact "
            f"Flex create_block_mask + fwd+bwd ({_ms(flex['time_s']) if flex else 'n/a'} ms)")
    else:
        lines.append("  paper pipeline: not run")
    ours4, dense4 = _best(rows, "4x", "fwd+bwd"), _best(rows, "4x", "fwd+bwd", DENSE_PREFIX)
    if ours4:
        lines.append(f"  4x, fwd+bwd, {ours4['method']} {_ms(ours4['time_s'])} ms: "
                     f"{ratio(ours4, dense4)} vs {dense_name(dense4)} "
                     f"({_ms(dense4['time_s']) if dense4 else 'n/a'} ms)")
    else:
        lines.append("  4x fwd+bwd: not run")
    fwd_rows = [r for r in rows if r["method"].startswith("ours[") and r["pass"] == "fwd"
                and r.get("status") == "ok"]
    big = _best(rows, "1M", "fwd")
    if big is None and fwd_rows:
        largest = max(fwd_rows, key=lambda r: r["n_tokens"])["config"]
        big = _best(rows, largest, "fwd")
        lines.append(f"  1M forward: not run; largest config run is {largest}:")
    if big:
        fb, ff = big.get("floor_bytes_s"), big.get("floor_flops_s")
        lines.append(
            f"  {big['config']}, fwd, {big['method']} {_ms(big['time_s'])} ms; bytes floor "
            f"{_ms(fb)} ms (copy {meta.get('copy_bandwidth_Bps', 0) / 1e9:.0f} GB/s), "
            f"arithmetic floor {_ms(ff)} ms (matmul {meta.get('matmul_flops', 0) / 1e12:.1f} "
            f"TFLOP/s); achieved {big['achieved_GBps']:.1f} GB/s, "
            f"{big['achieved_TFLOPs']:.3g} TFLOP/s"
            + (f" = {big['time_s'] / max(fb, ff):.1f}x the higher floor" if fb and ff else ""))
    checked = [r for r in rows if "check_ok" in r]
    bad = [r for r in checked if not r["check_ok"]]
    good = [r for r in checked if r["check_ok"]]
    if bad:
        lines.append(f"  exactness: {len(bad)} of {len(checked)} checks MISMATCH (above "
                     f"the {bad[0]['dtype']} tolerance "
                     f"{_tolerance(bad[0]['dtype']):.0e}): "
                     + ", ".join(f"{r['method']} {r['config']} {r['pass']} "
                                 f"{r['max_rel_diff']:.1e}" for r in bad))
    if good:
        worst = max(good, key=lambda r: r["max_rel_diff"])
        lines.append(f"  exactness: {len(good)} checks within tolerance, largest relative "
                     f"difference {worst['max_rel_diff']:.2e} ({worst['method']} vs "
                     f"{worst['check_ref']}, {worst['config']} {worst['pass']})")
    return lines


# --------------------------------------------------------------------------- rendering


TABLE_HEAD = ("| config | T | pairs | cand. mean / max | K_max | method | pass | time [ms] | "
              "peak extra | x dense | x flex | max rel diff | note |")


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [TABLE_HEAD, "|" + "---|" * TABLE_HEAD.count(" | ") + "---|"]
    for r in rows:
        ok = r.get("status") == "ok"
        t = r.get("n_tokens")
        note = r.get("reason", "") if not ok else r.get("note", "")
        if r.get("check_error"):
            note = f"check failed: {r['check_error']}"
        if not ok and r.get("status") != "skipped":
            note = f"{r.get('status')}: {note}"
        cells = [
            r["config"],
            f"{t:,}" if t else "",
            f"{r['pairs']:,}" if "pairs" in r else "",
            f"{r['mean_candidates']:.1f} / {r['max_candidates']}" if "pairs" in r else "",
            str(r.get("k_max", "")),
            r["method"],
            r["pass"],
            _ms(r["time_s"]) if ok else r.get("status", ""),
            cm.fmt_bytes(r["peak_bytes"]) if ok else (
                f"(~{cm.fmt_bytes(r['est_bytes'])})" if r.get("est_bytes") else ""),
            f"{r['speedup_vs_dense']:.2f}" if ok and r.get("speedup_vs_dense") else "",
            f"{r['speedup_vs_flex']:.2f}" if ok and r.get("speedup_vs_flex") else "",
            _check_cell(r),
            _short(note).replace("|", "/"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _check_cell(row: dict[str, Any]) -> str:
    if row.get("status") != "ok" or row.get("max_rel_diff") is None:
        return ""
    if row.get("check_ref") == row["method"]:
        return "ref"
    return f"{row['max_rel_diff']:.1e}" + (" MISMATCH" if row.get("check_ok") is False else "")


def _short(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def render_markdown(result: dict[str, Any], plots: dict[str, str]) -> str:
    meta = result["meta"]
    out = [
        f"# crossdepth_ops benchmark report: {meta.get('device')} / {meta.get('card')}",
        "",
        f"- date: {meta.get('date')}; command: `{meta.get('command')}`",
        f"- torch {meta.get('torch')}, CUDA {meta.get('cuda')}, dtype {meta.get('dtype')}, "
        f"H = {meta.get('heads')}, C = {meta.get('head_dim')}, repeats {meta.get('repeats')} "
        f"(median; more, up to 200, where they take under {meta.get('min_time_s', 0):g} s in all), "
        f"warm-up {meta.get('warmup')}",
        f"- measured copy bandwidth {meta.get('copy_bandwidth_Bps', 0) / 1e9:.1f} GB/s, matmul "
        f"{meta.get('matmul_flops', 0) / 1e12:.2f} TFLOP/s ({meta.get('matmul_desc')})",
        "- backends: " + ", ".join(f"{k}: {'available' if v is None else v}"
                                    for k, v in meta.get("backends", {}).items()),
        f"- neighbour-count check against cdo.window_neighbors: {meta.get('neighbor_checks')}",
        "",
        "```",
        *result["headline"],
        "```",
        "",
        "x dense / x flex: speed-up against dense flash SDPA / exact FlexAttention in the same "
        "pass (> 1 = faster); pipeline rows compare with dense fwd+bwd. Max rel diff: against "
        "the row marked ref (the first exact method that ran). Peak extra: memory "
        "above the inputs (CUDA allocator peak, or process RSS growth on CPU); in parentheses "
        "the estimated need of a skipped row.",
        "",
        markdown_table(result["rows"]),
    ]
    for name, path in plots.items():
        out += ["", f"![{name}]({path})"]
    return "\n".join(out) + "\n"


def plot(rows: list[dict[str, Any]], stem: Path) -> dict[str, Path]:
    """Time and peak memory against T, log-log, one line per method; fwd and fwd+bwd side
    by side (fwd+bwd also shows our pipeline, dashed). Multi-frame configs: hollow markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = sorted({r["method"] for r in rows})
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colors = {m: cycle[i % len(cycle)] for i, m in enumerate(methods)}  # same across plots
    files: dict[str, Path] = {}
    for metric, key, unit in (("time", "time_s", "ms"), ("memory", "peak_bytes", "MiB")):
        fig, axes = plt.subplots(1, 2, figsize=(13, 5), squeeze=False)
        for ax, pass_ in zip(axes[0], ("fwd", "fwd+bwd"), strict=True):
            shown = {pass_, "pipeline"} if pass_ == "fwd+bwd" else {pass_}
            series: dict[tuple[str, str], list[tuple[int, float, bool]]] = {}
            for r in rows:
                if r.get("status") != "ok" or r["pass"] not in shown or r.get(key) is None:
                    continue
                if r["pass"] == "pipeline" and not r["method"].startswith("ours["):
                    continue
                value = r[key] * 1e3 if unit == "ms" else r[key] / (1 << 20)
                series.setdefault((r["method"], r["pass"]), []).append(
                    (r["n_tokens"], max(value, 1e-3), r["n_frames"] > 1))
            for (method, kind), pts in sorted(series.items()):
                style = "o--" if kind == "pipeline" else "o-"
                label = method + (" pipeline" if kind == "pipeline" else "")
                single = sorted((t, y) for t, y, multi in pts if not multi)
                ax.plot([p[0] for p in single], [p[1] for p in single], style, label=label,
                        color=colors[method])
                multi = [(t, y) for t, y, m in pts if m]
                if multi:
                    ax.plot([p[0] for p in multi], [p[1] for p in multi], "o", mfc="none",
                            color=colors[method])
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("T (tokens)")
            ax.set_ylabel(f"{metric} [{unit}]")
            ax.set_title(f"{metric}, {pass_}")
            ax.grid(True, which="both", alpha=0.3)
            if series:
                ax.legend(fontsize=7)
        fig.suptitle("crossdepth_ops vs alternatives (hollow markers: 4-frame batch)")
        fig.tight_layout()
        path = stem.with_name(f"{stem.name}_{metric}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files[metric] = path
    return files


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", str(text).lower()).strip("-")[:40] or "unknown"


def write_outputs(result: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """JSON, markdown and plots under ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = result["meta"]
    stem = out_dir / (f"report_{meta['device']}_{_slug(meta.get('card'))}_"
                      f"{meta['date'].replace(':', '').replace('-', '')}"
                      + ("_merged" if len(meta.get("sources", [])) > 1 else ""))
    paths = {"json": stem.with_suffix(".json"), "md": stem.with_suffix(".md")}
    paths["json"].write_text(json.dumps(result, indent=1, default=str) + "\n")
    try:
        paths |= plot(result["rows"], stem)
    except Exception as exc:  # noqa: BLE001 - no plots is better than no report
        print(f"plots failed: {_describe(exc)}", file=sys.stderr)
    plots = {k: p.name for k, p in paths.items() if k in ("time", "memory")}
    paths["md"].write_text(render_markdown(result, plots))
    return paths


def update_docs(result: dict[str, Any], paths: dict[str, Path], docs: Path = DOCS) -> None:
    """Replace the marked results section of docs/benchmarks.md with this result."""
    text = docs.read_text()
    if DOCS_BEGIN not in text or DOCS_END not in text:
        raise SystemExit(f"{docs}: markers {DOCS_BEGIN!r} / {DOCS_END!r} not found")
    meta = result["meta"]

    def rel(p: Path) -> str:
        try:
            return str(Path("..") / p.resolve().relative_to(ROOT))
        except ValueError:
            return str(p)

    section = [
        DOCS_BEGIN,
        f"### {meta.get('card')} ({meta.get('device')}, {meta.get('dtype')}), {meta.get('date')}",
        "",
        (f"Produced by `{meta.get('command')}`" if len(meta.get("commands") or []) < 2 else
         "Merged (`--from-json`, later runs' rows replace earlier ones) from "
         + "; ".join(f"`{c}`" for c in meta["commands"]))
        + f" (torch {meta.get('torch')}, CUDA {meta.get('cuda')}); files: "
        f"[{paths['json'].name}]({rel(paths['json'])}).",
        "",
        "```",
        *result["headline"],
        "```",
        "",
        markdown_table(result["rows"]),
        "",
        *(f"![{k}]({rel(p)})" for k, p in paths.items() if k in ("time", "memory")),
        DOCS_END,
    ]
    head, rest = text.split(DOCS_BEGIN, 1)
    _, tail = rest.split(DOCS_END, 1)
    docs.write_text(head + "\n".join(section) + tail)


def _row_key(r: dict[str, Any]) -> tuple[str, str, str]:
    return r["config"], r["method"], r["pass"]


def merge_results(paths: Iterable[Path]) -> dict[str, Any]:
    """Rows of several results files (later files replace earlier rows of the same config,
    method and pass, except that a row that did not run never replaces one that did); meta
    of the first, with the union of configs and checks and the newest source's date (so the
    merged file is named after its newest rows and never overwrites its first source)."""
    merged: dict[str, Any] | None = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        if merged is None:
            merged = data
            merged["meta"].setdefault("sources", [])
            merged["meta"]["commands"] = [data["meta"].get("command")]
        else:
            ran = {_row_key(r) for r in merged["rows"] if r.get("status") == "ok"}
            new_rows = [r for r in data["rows"]
                        if r.get("status") == "ok" or _row_key(r) not in ran]
            keys = {_row_key(r) for r in new_rows}
            merged["rows"] = [r for r in merged["rows"] if _row_key(r) not in keys] + new_rows
            merged["meta"]["commands"].append(data["meta"].get("command"))
            merged["meta"]["checks"] = merged["meta"].get("checks", []) + \
                data["meta"].get("checks", [])
            merged["meta"]["neighbor_checks"] = {**merged["meta"].get("neighbor_checks", {}),
                                                 **data["meta"].get("neighbor_checks", {})}
        merged["meta"]["sources"].append(str(path))
        merged["meta"]["date"] = max(merged["meta"]["date"], data["meta"]["date"])
    if merged is None:
        raise SystemExit("--from-json: no files given")
    merged["rows"].sort(key=lambda r: (_config_size(r["config"]), r["config"]))
    return merged


# --------------------------------------------------------------------------- main


def measure_machine(device: torch.device, dtype: torch.dtype) -> dict[str, Any]:
    """Copy bandwidth and matmul rate of this device (for the floors)."""
    mm_dtype = dtype if device.type == "cuda" else torch.float32
    n = 8192 if device.type == "cuda" else 2048
    return {
        "copy_bandwidth_Bps": cm.measure_copy_bandwidth(device),
        "matmul_flops": cm.measure_matmul_rate(device, mm_dtype, n),
        "matmul_desc": f"{n}^3 {cm.dtype_name(mm_dtype)} matmul",
    }


def run_report(args: argparse.Namespace) -> dict[str, Any]:
    settings = resolve_settings(args)
    device, dtype = settings["device"], settings["dtype"]
    started = time.perf_counter()
    meta: dict[str, Any] = {
        **cm.machine_info(device),
        "date": dt.datetime.now().strftime("%Y-%m-%d-%H%M%S"),
        "command": "python -m benchmarks.report " + " ".join(sys.argv[1:]),
        "dtype": cm.dtype_name(dtype),
        "configs": settings["configs"],
        "repeats": settings["repeats"],
        "warmup": settings["warmup"],
        "max_call_s": settings["max_call_s"],
        "max_row_s": settings["max_row_s"],
        "min_time_s": settings["min_time_s"],
        "heads": cm.HEADS,
        "head_dim": cm.HEAD_DIM,
        "seed": args.seed,
        "backends": cm.backend_status(device),
    }
    meta |= measure_machine(device, dtype)
    partial = args.out / PARTIAL_NAME
    args.out.mkdir(parents=True, exist_ok=True)

    def write_partial(runner: Runner) -> None:
        # what a run stopped from outside (a time limit) leaves: render it with --from-json
        meta_now = meta | {"checks": runner.checks, "neighbor_checks": runner.neighbor_checks,
                           "partial": True, "wall_s": time.perf_counter() - started}
        tmp = partial.with_suffix(".tmp")
        tmp.write_text(json.dumps({"meta": meta_now, "rows": runner.rows}, default=str))
        tmp.replace(partial)

    runner = Runner(settings, args.seed, progress=not args.no_progress, on_row=write_partial)
    runner.run()
    meta["checks"] = runner.checks
    meta["neighbor_checks"] = runner.neighbor_checks
    meta["wall_s"] = time.perf_counter() - started
    return {"meta": meta, "rows": runner.rows}


def finish(result: dict[str, Any]) -> None:
    add_ratios(result["rows"])
    add_check_flags(result["rows"])
    add_floors(result["rows"], result["meta"])
    result["headline"] = headline(result["rows"], result["meta"])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    result = merge_results(args.from_json) if args.from_json else run_report(args)
    finish(result)
    paths = write_outputs(result, args.out)
    if not args.from_json:
        (args.out / PARTIAL_NAME).unlink(missing_ok=True)
    print(markdown_table(result["rows"]))
    print()
    for c in result["meta"].get("checks", []):
        diffs = ", ".join(f"{k} {c[k]:.1e}" for k in ("out", "dq", "dk", "dv") if k in c)
        print(f"check {c['config']} {c['pass']}: {c['method']} vs {c['reference']}: {diffs}")
    print("\n".join(result["headline"]))
    wall = result["meta"].get("wall_s")
    print(f"\nwrote {', '.join(str(p) for p in paths.values())}"
          + (f" ({wall:.0f} s)" if wall and not args.from_json else ""))
    if args.update_docs:
        update_docs(result, paths)
        print(f"updated {DOCS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
