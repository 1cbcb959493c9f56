"""Numbers derived from the report's rows: speed-ups, the floors, the exactness verdict and
the headline lines."""

from __future__ import annotations

import math
from typing import Any

import torch

from benchmarks import reference as ref
from benchmarks.inputs import parse_dtype
from benchmarks.runner import ms

# The largest relative difference (max over out, dq, dk, dv) to the float64 reference at
# which an exact method is still exact, per input dtype: in bf16/fp16 the methods round P,
# the partial sums and the outputs (a bf16 output alone is 2^-9 relative), in fp32 only the
# summation order and float32 arithmetic differ.
EXACT_TOLERANCE = {"bf16": 5e-2, "fp16": 5e-2, "fp32": 1e-4, "fp64": 1e-9}
# The dense SDPA rows (flash-pinned sdpa_dense, PyTorch's own choice sdpa_dense_auto): the
# ratios take the faster of them, best(rows, config, pass_, DENSE_PREFIX).
DENSE_PREFIX = "sdpa_dense"
CHECKED_PASSES = ("fwd", "fwd+bwd", "pipeline")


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
        dense_row = best(rows, r["config"], dense_pass, DENSE_PREFIX) if dense_pass else None
        dense = dense_row["time_s"] if dense_row else None
        flex = times.get((r["config"], "flex_exact", r["pass"]))
        r["speedup_vs_dense"] = dense / r["time_s"] if dense else None
        r["speedup_vs_flex"] = flex / r["time_s"] if flex else None


def tolerance(dtype: str) -> float:
    """EXACT_TOLERANCE of a dtype name (fp32's for names it does not list)."""
    return EXACT_TOLERANCE.get(dtype, EXACT_TOLERANCE["fp32"])


def add_check_flags(rows: list[dict[str, Any]]) -> None:
    """``check_ok`` on every row checked against the reference: its largest relative
    difference is within the tolerance of its dtype (not finite: not ok)."""
    for r in rows:
        diff = r.get("max_rel_diff")
        if (r.get("status") == "ok" and r.get("check_ref") == ref.NAME
                and isinstance(diff, (int, float))):
            r["check_ok"] = bool(math.isfinite(diff) and diff <= tolerance(r["dtype"]))


def exactness(rows: list[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """The exactness verdict of a report: "FAILED" when an exact method's row errored, its
    check failed or exceeded the tolerance, a neighbour-count check disagreed or a reference
    could not be computed; else "not checked" / "partly checked" when no exact row or not
    every exact row that ran has a check (rows of an older report); else "passed"."""
    failures: list[str] = []
    unchecked: list[str] = []
    checked = 0
    for r in rows:
        if not r.get("exact"):
            continue
        where = f"{r['method']} {r['config']} {r['pass']}"
        if r.get("status") == "error":
            failures.append(f"{where}: {r.get('reason', '')[:200]}")
        elif r.get("status") != "ok" or r["pass"] not in CHECKED_PASSES:
            continue
        elif r.get("check_error"):
            failures.append(f"{where}: check failed: {r['check_error'][:200]}")
        elif "check_ok" not in r:
            unchecked.append(where)
        elif not r["check_ok"]:
            failures.append(f"{where}: relative difference {r['max_rel_diff']:.1e} above the "
                            f"{r['dtype']} tolerance {tolerance(r['dtype']):.0e}")
        else:
            checked += 1
    for config, verdict in meta.get("neighbor_checks", {}).items():
        if verdict != "agree" and not verdict.startswith("skipped"):
            failures.append(f"neighbour counts {config}: {verdict}")
    for config, summary in meta.get("references", {}).items():
        if "error" in summary:
            failures.append(f"reference {config}: {summary['error']}")
        elif not summary.get("counts_agree"):
            failures.append(f"reference {config}: the window rule's pair counts differ from "
                            "candidate_counts")
    if failures:
        verdict = "FAILED"
    elif unchecked or not checked:
        verdict = "partly checked" if checked else "not checked"
    else:
        verdict = "passed"
    return {"verdict": verdict, "checked": checked, "failures": failures,
            "unchecked": unchecked}


def add_floors(rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    """For exact forward rows: the bytes floor (read q, k, v and write out once at the
    measured copy bandwidth), the arithmetic floor (pairs * H * C * 4 flops at the measured
    matmul rate) and the achieved GB/s and TFLOP/s."""
    bandwidth, rate = meta.get("copy_bandwidth_Bps"), meta.get("matmul_flops")
    for r in rows:
        if r.get("status") != "ok" or r["pass"] != "fwd" or not r["exact"]:
            continue
        elt = torch.empty((), dtype=parse_dtype(r["dtype"])).element_size()
        nbytes = 4 * r["n_tokens"] * meta["heads"] * meta["head_dim"] * elt
        flops = 4 * r["pairs"] * meta["heads"] * meta["head_dim"]
        r["floor_bytes_s"] = nbytes / bandwidth if bandwidth else None
        r["floor_flops_s"] = flops / rate if rate else None
        r["achieved_GBps"] = nbytes / r["time_s"] / 1e9
        r["achieved_TFLOPs"] = flops / r["time_s"] / 1e12


def best(rows: list[dict[str, Any]], config: str, pass_: str, prefix: str = "ours["
          ) -> dict[str, Any] | None:
    found = [r for r in rows if r["config"] == config and r["pass"] == pass_
             and r["method"].startswith(prefix) and r.get("status") == "ok"]
    return min(found, key=lambda r: r["time_s"]) if found else None


def find(rows: list[dict[str, Any]], config: str, method: str, pass_: str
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

    pipe = best(rows, "paper", "pipeline")
    dense = best(rows, "paper", "fwd+bwd", DENSE_PREFIX)
    flex = find(rows, "paper", "flex_exact", "pipeline")
    if pipe:
        lines.append(
            f"  paper, pipeline (bin + sort + attention fwd+bwd), {pipe['method']} "
            f"{ms(pipe['time_s'])} ms: {ratio(pipe, dense)} vs {dense_name(dense)} fwd+bwd "
            f"({ms(dense['time_s']) if dense else 'n/a'} ms), {ratio(pipe, flex)} vs exact "
            f"Flex create_block_mask + fwd+bwd ({ms(flex['time_s']) if flex else 'n/a'} ms)")
    else:
        lines.append("  paper pipeline: not run")
    ours4, dense4 = best(rows, "4x", "fwd+bwd"), best(rows, "4x", "fwd+bwd", DENSE_PREFIX)
    if ours4:
        lines.append(f"  4x, fwd+bwd, {ours4['method']} {ms(ours4['time_s'])} ms: "
                     f"{ratio(ours4, dense4)} vs {dense_name(dense4)} "
                     f"({ms(dense4['time_s']) if dense4 else 'n/a'} ms)")
    else:
        lines.append("  4x fwd+bwd: not run")
    fwd_rows = [r for r in rows if r["method"].startswith("ours[") and r["pass"] == "fwd"
                and r.get("status") == "ok"]
    big = best(rows, "1M", "fwd")
    if big is None and fwd_rows:
        largest = max(fwd_rows, key=lambda r: r["n_tokens"])["config"]
        big = best(rows, largest, "fwd")
        lines.append(f"  1M forward: not run; largest config run is {largest}:")
    if big:
        fb, ff = big.get("floor_bytes_s"), big.get("floor_flops_s")
        lines.append(
            f"  {big['config']}, fwd, {big['method']} {ms(big['time_s'])} ms; bytes floor "
            f"{ms(fb)} ms (copy {meta.get('copy_bandwidth_Bps', 0) / 1e9:.0f} GB/s), "
            f"arithmetic floor {ms(ff)} ms (matmul {meta.get('matmul_flops', 0) / 1e12:.1f} "
            f"TFLOP/s); achieved {big['achieved_GBps']:.1f} GB/s, "
            f"{big['achieved_TFLOPs']:.3g} TFLOP/s"
            + (f" = {big['time_s'] / max(fb, ff):.1f}x the higher floor" if fb and ff else ""))
    lines += exactness_lines(rows, meta)
    return lines




def exactness_lines(rows: list[dict[str, Any]], meta: dict[str, Any]) -> list[str]:
    """The headline's exactness lines: the verdict, the largest difference, the seam."""
    verdict = meta.get("exactness") or exactness(rows, meta)
    good = [r for r in rows if r.get("check_ok")]
    line = f"  exactness against the float64 reference: {verdict['verdict']}, " \
           f"{verdict['checked']} checks within tolerance"
    if good:
        worst = max(good, key=lambda r: r["max_rel_diff"])
        line += (f", largest relative difference {worst['max_rel_diff']:.2e} "
                 f"({worst['method']}, {worst['config']} {worst['pass']})")
    lines = [line]
    seam = {c: s["seam_pairs"] for c, s in meta.get("references", {}).items()
            if "seam_pairs" in s}
    if seam:
        lines.append("  seam-crossing candidate pairs in the reference sample: "
                     + ", ".join(f"{c} {n}" for c, n in seam.items()))
    lines += [f"  FAILED {f}" for f in verdict["failures"][:10]]
    if len(verdict["failures"]) > 10:
        lines.append(f"  ... and {len(verdict['failures']) - 10} more (see the JSON)")
    if verdict["unchecked"]:
        lines.append(f"  not checked against the reference: {len(verdict['unchecked'])} exact "
                     f"rows (e.g. {verdict['unchecked'][0]})")
    return lines
