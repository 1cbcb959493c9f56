"""Rendering the report: the markdown table and page, the plots, the files of a card's
folder, and the merge of several results files."""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from benchmarks import reference as ref
from benchmarks.inputs import config_size
from benchmarks.measure import fmt_bytes
from benchmarks.runner import describe, ms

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
            ms(r["time_s"]) if ok else r.get("status", ""),
            fmt_bytes(r["peak_bytes"]) if ok else (
                f"(~{fmt_bytes(r['est_bytes'])})" if r.get("est_bytes") else ""),
            f"{r['speedup_vs_dense']:.2f}" if ok and r.get("speedup_vs_dense") else "",
            f"{r['speedup_vs_flex']:.2f}" if ok and r.get("speedup_vs_flex") else "",
            _check_cell(r),
            _short(note).replace("|", "/"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _check_cell(row: dict[str, Any]) -> str:
    if row.get("status") != "ok" or row.get("check_ref") != ref.NAME:
        return ""
    if row.get("check_error"):
        return "FAILED"
    return f"{row['max_rel_diff']:.1e}" + (" MISMATCH" if row.get("check_ok") is False else "")


def _short(text: str, limit: int = 160) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


def card_folder(meta: dict[str, Any]) -> str:
    """The folder name of a results file's card: ``<device>_<card slug>``, e.g.
    cuda_nvidia-h100-80gb-hbm3, cpu_amd-epyc."""
    slug = re.sub(r"[^a-z0-9]+", "-", str(meta.get("card", "")).lower()).strip("-")[:40]
    return f"{meta.get('device', 'unknown')}_{slug or 'unknown'}"


def render_markdown(result: dict[str, Any], plots: dict[str, str]) -> str:
    """The report page of a finished result (``summary.finish`` applied): its setting, the
    headline, the methods that could not run (one line each), the table and the plots."""
    meta = result["meta"]
    commands = meta.get("commands") or [meta.get("command")]
    out = [
        f"# crossdepth_ops benchmark report: {meta.get('device')} / {meta.get('card')}",
        "",
        f"- date: {meta.get('date')}; "
        + ("command: " if len(commands) == 1 else "merged from: ")
        + "; ".join(f"`{c}`" for c in commands),
        f"- torch {meta.get('torch')}, CUDA {meta.get('cuda')}, dtype {meta.get('dtype')}, "
        f"H = {meta.get('heads')}, C = {meta.get('head_dim')}, repeats {meta.get('repeats')} "
        f"(median; more, up to 200, where they take under {meta.get('min_time_s', 0):g} s in all), "
        f"warm-up {meta.get('warmup')}",
        f"- measured copy bandwidth {meta.get('copy_bandwidth_Bps', 0) / 1e9:.1f} GB/s, matmul "
        f"{meta.get('matmul_flops', 0) / 1e12:.2f} TFLOP/s ({meta.get('matmul_desc')})",
        f"- rigs turned by {meta.get('yaw_offset_deg', 0):g} degrees of yaw; neighbour-count "
        f"check against cdo.window_neighbors: {meta.get('neighbor_checks')}",
    ]
    out += [f"- not available here: {name}: {reason}"
            for name, reason in meta.get("unavailable", {}).items()]
    out += [
        "",
        "```",
        *result["headline"],
        "```",
        "",
        "x dense / x flex: speed-up against dense flash SDPA / exact FlexAttention in the same "
        "pass (> 1 = faster); pipeline rows compare with dense fwd+bwd. Max rel diff: the "
        "largest relative difference of out (and dq, dk, dv) to a float64 reference computed "
        "on a token sample from the pairwise window rule (`benchmarks/reference.py`). Peak "
        "extra: memory above the inputs (CUDA allocator peak, or process RSS growth on CPU); "
        "in parentheses the estimated need of a skipped row.",
        "",
        markdown_table(result["rows"]),
    ]
    for name, path in plots.items():
        out += ["", f"![{name}]({path})"]
    return "\n".join(out) + "\n"


def plot(rows: list[dict[str, Any]], out_dir: Path) -> dict[str, Path]:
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
        path = out_dir / f"{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files[metric] = path
    return files


REPORT_FILES = ("report.json", "report.md", "time.png", "memory.png")


def write_outputs(result: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """report.json, report.md, time.png and memory.png in ``out_dir`` (replacing what a
    previous report left there); returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in REPORT_FILES:
        (out_dir / name).unlink(missing_ok=True)
    paths = {"json": out_dir / "report.json", "md": out_dir / "report.md"}
    paths["json"].write_text(json.dumps(result, indent=1, default=str) + "\n")
    try:
        paths |= plot(result["rows"], out_dir)
    except Exception as exc:  # noqa: BLE001 - no plots is better than no report
        print(f"plots failed: {describe(exc)}", file=sys.stderr)
    plots = {k: p.name for k, p in paths.items() if k in ("time", "memory")}
    paths["md"].write_text(render_markdown(result, plots))
    return paths


def _row_key(r: dict[str, Any]) -> tuple[str, str, str]:
    return r["config"], r["method"], r["pass"]


def merge_results(paths: Iterable[Path]) -> dict[str, Any]:
    """Rows of several results files: later files replace earlier rows of the same config,
    method and pass, except that a row that did not run never replaces one that did. Meta of
    the first, with the union of the per-config checks and unavailable methods, every
    source's command and the newest source's date."""
    merged: dict[str, Any] | None = None
    for path in paths:
        data = json.loads(Path(path).read_text())
        meta = data["meta"]
        commands = meta.get("commands") or [meta.get("command")]
        if merged is None:
            merged = data
            merged["meta"]["commands"] = list(commands)
            merged["meta"]["sources"] = []
        else:
            by_key = {_row_key(r): r for r in merged["rows"]}
            for r in data["rows"]:
                old = by_key.get(_row_key(r))
                if r.get("status") == "ok" or old is None or old.get("status") != "ok":
                    by_key[_row_key(r)] = r
            merged["rows"] = list(by_key.values())
            merged["meta"]["commands"] += commands
            for key in ("neighbor_checks", "references", "unavailable"):
                merged["meta"][key] = {**merged["meta"].get(key, {}), **meta.get(key, {})}
            merged["meta"]["date"] = max(merged["meta"]["date"], meta["date"])
        merged["meta"]["sources"].append(Path(path).name)
    if merged is None:
        raise SystemExit("--from-json: no files given")
    merged["rows"].sort(key=lambda r: (config_size(r["config"]), r["config"]))
    return merged
