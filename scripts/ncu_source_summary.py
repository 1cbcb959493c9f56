"""Where a kernel's warps wait, by instruction or source line: a summary of an
``ncu --import REP --page source --csv --print-source sass`` (or ``cuda``) export.

    python3 scripts/ncu_source_summary.py EXPORT.csv [--top 40]

The export has one row per SASS instruction (or CUDA source line, with its "File Path"
sections) and, among its columns, the PC-sampling counts ("Warp Stall Sampling (All
Samples)", "... (Not-issued Samples)") and "Instructions Executed" when the report holds the
SourceCounters section. Printed: the total of every numeric column, the rows that hold the
most stall samples (with their share and running total) and, for SASS, the samples by opcode.
The column names are found by their words, not fixed positions, so exports of other ncu
versions read the same; an export without a sampling column prints its header and exits 2
(scripts/device_run.sh's ``ncusrc`` stage writes these exports; the 4x backward's waits are
the open question of benchmarks/notes_cuda.md, sessions 46-47).
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

SAMPLES = "warp stall sampling (all"  # the primary column's name, lower case, a prefix


def _number(text: str) -> float | None:
    t = text.strip().replace(",", "")
    if not t:
        return None
    try:
        return float(t)
    except ValueError:
        return None


@dataclass
class Export:
    """One export: its header, its data rows and the section (file) each row came from."""

    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    sections: list[str] = field(default_factory=list)

    def column(self, *words: str) -> int | None:
        """Index of the first column whose lower-case name contains all ``words``."""
        for i, name in enumerate(self.header):
            low = name.lower()
            if all(w in low for w in words):
                return i
        return None


def read_export(lines: Sequence[str]) -> Export | None:
    """Parse the CSV text of a source-page export; None when no header row with a sampling
    column is found. Rows before the header (ncu's own messages) are skipped; a row of one
    cell, or one that starts with "File Path", opens a new section (the file of the rows
    that follow)."""
    reader = list(csv.reader(lines))
    start = next((i for i, r in enumerate(reader) if any(SAMPLES in c.lower() for c in r)),
                 None)
    if start is None:
        return None
    ex = Export(header=[c.strip() for c in reader[start]])
    section = ""
    for r in reader[start + 1:]:
        cells = [c for c in r if c.strip()]
        if not cells:
            continue
        if len(cells) == 1 or r[0].strip().lower().startswith("file path"):
            section = " ".join(c.strip() for c in cells)
            continue
        if [c.strip() for c in r] == ex.header:  # a repeated header (one per section)
            continue
        ex.rows.append(r)
        ex.sections.append(section)
    return ex


def summarize(ex: Export, top: int = 40) -> str:
    """The summary text of one export (see the module docstring)."""
    s_col = ex.column(SAMPLES)
    assert s_col is not None
    src_col = ex.column("source")
    key_col = ex.column("address")
    if key_col is None:
        key_col = ex.column("line")
    out: list[str] = []
    # totals of the numeric columns (a column counts as numeric when most rows parse)
    totals: dict[str, float] = {}
    for i, name in enumerate(ex.header):
        vals = [_number(r[i]) for r in ex.rows if i < len(r)]
        nums = [v for v in vals if v is not None]
        if nums and len(nums) >= 0.5 * len(vals) and i != key_col:
            totals[name] = sum(nums)
    out.append(f"rows: {len(ex.rows)}")
    for name, v in totals.items():
        out.append(f"total {name}: {v:,.0f}")
    total = totals.get(ex.header[s_col], 0.0) or 1.0

    def samples(r: list[str]) -> float:
        return (_number(r[s_col]) if s_col < len(r) else None) or 0.0

    ranked = sorted(range(len(ex.rows)), key=lambda j: -samples(ex.rows[j]))
    shown_cols = [i for i, n in enumerate(ex.header)
                  if i != s_col and n in totals and ("stall" in n.lower()
                                                     or "executed" in n.lower())]
    out.append("")
    out.append(f"top {top} rows by {ex.header[s_col]} (share, running share"
               + "".join(f", {ex.header[i]}" for i in shown_cols) + "):")
    run = 0.0
    for j in ranked[:top]:
        r = ex.rows[j]
        v = samples(r)
        if v <= 0:
            break
        run += v
        key = r[key_col].strip() if key_col is not None and key_col < len(r) else str(j)
        src = r[src_col].strip() if src_col is not None and src_col < len(r) else ""
        extra = "".join(f" {r[i].strip()}" for i in shown_cols if i < len(r))
        sec = f" [{Path(ex.sections[j]).name}]" if ex.sections[j] else ""
        out.append(f"{v / total:6.1%} {run / total:6.1%} {key}{sec}:{extra}  {src[:110]}")
    # SASS: samples by opcode (the source cell's first word, predicates such as @P0 skipped)
    if src_col is not None and key_col is not None and "address" in ex.header[key_col].lower():
        by_op: dict[str, float] = defaultdict(float)
        for r in ex.rows:
            words = r[src_col].split() if src_col < len(r) else []
            words = [w for w in words if not w.startswith("@")]
            if words:
                by_op[words[0].split(".")[0]] += samples(r)
        out.append("")
        out.append("samples by opcode:")
        for op, v in sorted(by_op.items(), key=lambda kv: -kv[1])[:25]:
            if v <= 0:
                break
            out.append(f"{v / total:6.1%} {op}")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("export", type=Path, help="an ncu --page source --csv export")
    ap.add_argument("--top", type=int, default=40, help="rows to list (default 40)")
    args = ap.parse_args(argv)
    lines = args.export.read_text(errors="replace").splitlines()
    ex = read_export(lines)
    if ex is None:
        print(f"{args.export}: no '{SAMPLES}...' column; its first lines:", file=sys.stderr)
        for line in lines[:5]:
            print(line[:300], file=sys.stderr)
        return 2
    print(f"== {args.export.name}")
    print(summarize(ex, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
