"""The report's runner: every (config, method, pass) row, timed, measured and, for the exact
methods, checked against the independent reference (``benchmarks.reference``)."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

import torch

from benchmarks import reference as ref
from benchmarks.inputs import (
    SEAM_YAW_DEG,
    BenchInputs,
    config_size,
    dtype_name,
    make_inputs,
    parse_config,
)
from benchmarks.measure import (
    available_memory,
    fmt_bytes,
    measure_peak_extra,
    time_callable,
    timed_once,
)
from benchmarks.methods import PASSES, Method, methods_for, run_pass

NEIGHBOR_CHECK_MAX_PAIRS = 50_000_000  # explicit lists beyond this would be > 400 MB
CHECKED_PASSES = ("fwd", "fwd+bwd", "pipeline")


def status(state: str, reason: str) -> dict[str, Any]:
    """The status fields of a row."""
    return {"status": state, "reason": reason}


def describe(exc: BaseException) -> str:
    """One line naming an exception: its type and the start of its message."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}"


def ms(seconds: float | None) -> str:
    """Seconds as milliseconds, three significant digits below 100 ms; "n/a" for None."""
    if seconds is None:
        return "n/a"
    value = seconds * 1e3
    return f"{value:.3g}" if value < 100 else f"{value:,.0f}"


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


class _NoBar:
    """What the runner calls on its progress bar, doing nothing (``--no-progress``, where tqdm
    need not be installed)."""

    def set_postfix_str(self, text: str) -> None:
        pass

    def update(self) -> None:
        pass

    def close(self) -> None:
        pass


class Runner:
    """Runs every (config, method, pass) row and collects the results.

    ``rows``: one dict per row; ``unavailable``: method -> why it cannot run here (such
    methods get no rows); ``references``: config -> the reference's summary (or its error);
    ``neighbor_checks``: config -> whether ``candidate_counts`` agrees with
    ``cdo.window_neighbors``.
    """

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
        self.unavailable: dict[str, str] = {}
        self.references: dict[str, dict[str, Any]] = {}
        self.neighbor_checks: dict[str, str] = {}
        # (method, pass) -> (cost, seconds) of the last run, to extrapolate to bigger configs
        self.measured: dict[tuple[str, str], tuple[float, float]] = {}
        self.started = time.monotonic()
        methods = methods_for(self.device)
        if settings["methods"]:
            unknown = set(settings["methods"]) - {m.name for m in methods}
            if unknown:
                raise SystemExit(f"--methods: unknown {sorted(unknown)}; "
                                 f"known: {[m.name for m in methods]}")
            methods = [m for m in methods if m.name in settings["methods"]]
        for m in methods:
            reason = m.unavailable_reason(self.device, self.dtype)
            if reason is not None:
                self.unavailable[m.name] = reason
                self._log(f"{m.name}: not available ({reason})")
        self.methods = [m for m in methods if m.name not in self.unavailable]

    def passes(self, method: Method) -> list[str]:
        keep = {"fwd", "fwd+bwd"} | ({"grid"} if method.has_prepare else set())
        return [p for p in PASSES if p in keep or (p == "pipeline" and method.has_pipeline)]

    def run(self) -> None:
        configs = sorted(self.s["configs"], key=config_size)
        total = len(configs) * sum(len(self.passes(m)) for m in self.methods)
        if self.progress:
            from tqdm import tqdm

            bar: Any = tqdm(total=total, desc="report", unit="row", dynamic_ncols=True)
        else:
            bar = _NoBar()
        for config in configs:
            bar.set_postfix_str(f"{config}: inputs")
            try:
                inp = make_inputs(config, self.device, self.dtype, seed=self.seed,
                                  yaw_offset_deg=SEAM_YAW_DEG)
            except Exception as exc:  # noqa: BLE001 - recorded, the other configs still run
                for method in self.methods:
                    for pass_ in self.passes(method):
                        self.rows.append(self._base_row(config, None, method, pass_)
                                         | status("error", describe(exc)))
                        bar.update()
                        self._row_done(self.rows[-1])
                continue
            self._check_neighbors(inp)
            reference = self._reference(inp)
            self._run_config(inp, reference, bar)
            del inp, reference
            _free(self.device)
        bar.close()

    def _log(self, line: str) -> None:
        if not self.progress:
            print(f"[{time.monotonic() - self.started:6.0f} s] {line}", flush=True)

    def _row_done(self, row: dict[str, Any]) -> None:
        took = f" {ms(row['time_s'])} ms" if row.get("time_s") is not None else ""
        why = f" ({row['reason'][:100]})" if row.get("reason") else ""
        self._log(f"{row['config']} {row['method']} {row['pass']}: {row['status']}{took}{why}")
        if self.on_row is not None:
            self.on_row(self)

    def _check_neighbors(self, inp: BenchInputs) -> None:
        """The cell-based candidate counts agree with cdo.window_neighbors' lists."""
        import crossdepth_ops as cdo

        if inp.stats.pairs > NEIGHBOR_CHECK_MAX_PAIRS:
            self.neighbor_checks[inp.config] = "skipped (too many pairs for explicit lists)"
            return
        try:
            nbr_offsets, _ = cdo.window_neighbors(inp.grid)
            same = bool(torch.equal(nbr_offsets.diff(), inp.counts))
            self.neighbor_checks[inp.config] = "agree" if same else "MISMATCH"
        except Exception as exc:  # noqa: BLE001
            self.neighbor_checks[inp.config] = f"error: {describe(exc)}"

    def _reference(self, inp: BenchInputs) -> ref.Reference | None:
        """The float64 reference of this config, its summary recorded (None on an error)."""
        start = time.monotonic()
        try:
            reference = ref.compute(inp, seed=self.seed)
        except Exception as exc:  # noqa: BLE001 - the check then fails, the timings still run
            self.references[inp.config] = {"error": describe(exc)}
            return None
        self.references[inp.config] = reference.summary() | {
            "seconds": time.monotonic() - start, "yaw_offset_deg": inp.yaw_offset_deg}
        return reference

    def _run_config(self, inp: BenchInputs, reference: ref.Reference | None, bar: Any) -> None:
        for method in self.methods:
            skipped: str | None = None
            failed: str | None = None
            state: Any = None
            too_big = False
            if method.has_prepare:
                # skip before allocating the state when not even its forward would fit
                need = max(method.estimate_bytes(inp, p) for p in ("grid", "fwd"))
                free = available_memory(self.device)
                if need > free:
                    skipped = f"needs ~{fmt_bytes(need)}, {fmt_bytes(free)} available"
                    too_big = True
            if skipped is None:
                try:
                    state = method.shared_state(inp)
                except torch.OutOfMemoryError as exc:
                    failed = f"OOM while preparing: {describe(exc)}"
                except Exception as exc:  # noqa: BLE001
                    failed = f"prepare failed: {describe(exc)}"
            for pass_ in self.passes(method):
                bar.set_postfix_str(f"{inp.config}: {method.name} {pass_}")
                row = self._base_row(inp.config, inp, method, pass_)
                budget = self.s.get("budget_s")
                if skipped is None and budget and time.monotonic() - self.started > budget:
                    skipped = f"--budget-s {budget:g} spent before this row"
                if skipped is not None:
                    row |= status("skipped", skipped)
                    if too_big:
                        row["est_bytes"] = method.estimate_bytes(inp, pass_)
                elif failed is not None:
                    row |= status("error", failed)
                else:
                    row |= self._run_row(inp, method, pass_, state, reference)
                if method.note:
                    row["note"] = method.note
                self.rows.append(row)
                bar.update()
                self._row_done(row)
            del state
            _free(self.device)

    def _run_row(self, inp: BenchInputs, method: Method, pass_: str, state: Any,
                 reference: ref.Reference | None) -> dict[str, Any]:
        need = method.estimate_bytes(inp, pass_)
        free = available_memory(self.device)
        if need > free:
            return status("skipped", f"needs ~{fmt_bytes(need)}, "
                                     f"{fmt_bytes(free)} available") | {"est_bytes": need}
        cost = method.cost(inp)
        last = self.measured.get((method.name, pass_))
        if last is not None:
            estimate = last[1] * cost / max(last[0], 1.0)
            if estimate > self.s["max_call_s"]:
                return status("skipped", f"~{estimate:.0f} s per call estimated (> "
                                         f"--max-call-s {self.s['max_call_s']:g})"
                              ) | {"est_bytes": need}
        fn = run_pass(method, inp, pass_, state)
        kwargs = {"repeats": self.s["repeats"], "max_total_s": self.s["max_row_s"],
                  "min_total_s": self.s["min_time_s"]}
        try:
            if self.device.type == "cuda":
                # warm-up first: compilation and autotuning must not count as peak memory
                timing = time_callable(fn, self.device, warmup=self.s["warmup"], **kwargs)
                peak, outputs = measure_peak_extra(fn, self.device)
            else:
                # nothing compiles on CPU: the first call is the memory pass and the warm-up
                first: list[Any] = []
                seconds = timed_once(lambda: first.append(measure_peak_extra(fn, self.device)),
                                     self.device)
                peak, outputs = first[0]
                timing = time_callable(fn, self.device, warmup=self.s["warmup"] - 1,
                                       first_call=seconds, **kwargs)
        except torch.OutOfMemoryError as exc:
            return status("oom", describe(exc)) | {"est_bytes": need}
        except Exception as exc:  # noqa: BLE001 - a failing method must not end the report
            return status("error", describe(exc)) | {"est_bytes": need}
        self.measured[(method.name, pass_)] = (cost, timing.median)
        row = status("ok", "") | {
            "time_s": timing.median, "time_max_s": timing.maximum, "times_s": timing.times,
            "first_call_s": timing.first_call, "peak_bytes": peak, "est_bytes": need,
        }
        if method.exact and pass_ in CHECKED_PASSES:
            row |= self._check(pass_, outputs, reference)
        del outputs
        return row

    def _check(self, pass_: str, outputs: Any, reference: ref.Reference | None
               ) -> dict[str, Any]:
        """Relative differences of out (and dq, dk, dv) to the float64 reference."""
        if reference is None:
            return {"check_ref": ref.NAME, "check_error": "no reference for this config"}
        try:
            diffs = reference.diffs(pass_, outputs)
        except Exception as exc:  # noqa: BLE001
            return {"check_ref": ref.NAME, "check_error": describe(exc)}
        return {"check_ref": ref.NAME, "diffs": diffs, "max_rel_diff": max(diffs.values())}

    def _base_row(self, config: str, inp: BenchInputs | None, method: Method,
                  pass_: str) -> dict[str, Any]:
        stats = inp.stats.as_dict() if inp is not None else {}
        return {"config": config, "n_frames": parse_config(config)[1], **stats,
                "method": method.name, "exact": method.exact, "pass": pass_,
                "dtype": dtype_name(self.dtype)}
