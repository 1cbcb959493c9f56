"""Where a kernel's warps wait, by instruction or source line: a summary of an
``ncu --import REP --page source --csv --print-source sass`` (or ``cuda``) export.

    python3 scripts/ncu_source_summary.py EXPORT.csv [--top 40] [--listing LISTING.sass]

The export has one row per SASS instruction (or CUDA source line, with its "File Path"
sections) and, among its columns, the PC-sampling counts ("Warp Stall Sampling (All
Samples)", "... (Not-issued Samples)") and "Instructions Executed" when the report holds the
SourceCounters section. Printed: the total of every numeric column, the rows that hold the
most stall samples (with their share and running total) and, for SASS, the samples by opcode.
The column names are found by their words, not fixed positions, so exports of other ncu
versions read the same; an export without a sampling column prints its header and exits 2.
ncu 2025's SASS export lists each instruction twice (the whole table again): repeated rows
are dropped. An export of the attention backward at 4x, for example (the build has
-lineinfo)::

    ncu --kernel-name regex:attention_bwd --launch-skip 2 --launch-count 2 \
        --section WarpStateStats --section SourceCounters --import-source yes -o bwd \
        python scripts/profile_cuda.py --configs 4x --plain 3
    ncu -i bwd.ncu-rep --page source --csv --print-source sass --launch-count 1 > bwd.csv

ncu's CUDA-line page (``--print-source cuda``) can come back without its metric columns,
so the lines come from the build instead: ``--listing`` takes ``nvdisasm -g`` output of the
kernels' cubins (``cuobjdump -xelf all`` of the objects). The function whose instructions
match the export's (same count, nearly all opcodes equal) gives each address its source line
(the innermost one, as ``-g`` prints it), and the summary adds the lines that hold the most
samples, with their stall reasons and source text.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from collections import Counter, defaultdict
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


def _value(r: list[str], i: int | None) -> float:
    """Cell ``i`` of row ``r`` as a number; 0 where it is missing or not a number."""
    return (_number(r[i]) if i is not None and i < len(r) else None) or 0.0


def _opcode(text: str) -> str:
    """The opcode of a SASS source cell: its first word, predicates such as @P0 skipped."""
    words = [w for w in text.split() if not w.startswith("@")]
    return words[0] if words else ""


@dataclass
class Export:
    """One export: its header, its data rows and the section (file) each row came from."""

    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    sections: list[str] = field(default_factory=list)
    repeated: int = 0  # rows dropped as repeats of earlier ones

    def column(self, *words: str) -> int | None:
        """Index of the first column whose lower-case name contains all ``words``."""
        for i, name in enumerate(self.header):
            low = name.lower()
            if all(w in low for w in words):
                return i
        return None

    def stall_columns(self) -> list[int]:
        """The per-reason stall sample columns (``stall_*``, not the not-issued ones)."""
        return [i for i, n in enumerate(self.header)
                if n.lower().startswith("stall_") and "not issued" not in n.lower()]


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
    seen: set[tuple[str, ...]] = set()
    for r in reader[start + 1:]:
        cells = [c for c in r if c.strip()]
        if not cells:
            continue
        if r[0].strip().lower() == "kernel name":  # the table listed again after it
            continue
        if len(cells) == 1 or r[0].strip().lower().startswith(("file path", "file name")):
            section = " ".join(c.strip() for c in cells)
            continue
        if [c.strip() for c in r] == ex.header:  # a repeated header (one per section)
            continue
        key = (section, *r)
        if key in seen:  # the table listed again (ncu 2025, SASS)
            ex.repeated += 1
            continue
        seen.add(key)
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
    out.append(f"rows: {len(ex.rows)}"
               + (f" ({ex.repeated} repeated rows dropped)" if ex.repeated else ""))
    for name, v in totals.items():
        out.append(f"total {name}: {v:,.0f}")
    total = totals.get(ex.header[s_col], 0.0) or 1.0

    def samples(r: list[str]) -> float:
        return _value(r, s_col)

    ranked = sorted(range(len(ex.rows)), key=lambda j: -samples(ex.rows[j]))
    # beside each row: the not-issued samples and instructions executed, then its three
    # largest stall reasons
    shown_cols = [i for i, n in enumerate(ex.header)
                  if i != s_col and n in totals and (n.lower() == "instructions executed"
                                                     or "not-issued" in n.lower())]
    stall_cols = [i for i in ex.stall_columns() if ex.header[i] in totals]

    def reasons(r: list[str]) -> str:
        vals = sorted(((_value(r, i), ex.header[i][len("stall_"):])
                       for i in stall_cols if i < len(r)), reverse=True)[:3]
        text = ", ".join(f"{k} {v:,.0f}" for v, k in vals if v > 0)
        return f" [{text}]" if text else ""

    out.append("")
    out.append(f"top {top} rows by {ex.header[s_col]} (share, running share"
               + "".join(f", {ex.header[i]}" for i in shown_cols)
               + (", top stall reasons" if stall_cols else "") + "):")
    run = 0.0
    for j in ranked[:top]:
        r = ex.rows[j]
        v = samples(r)
        if v <= 0:
            break
        run += v
        key = r[key_col].strip() if key_col is not None and key_col < len(r) else str(j)
        src = r[src_col].strip() if src_col is not None and src_col < len(r) else ""
        extra = "".join(f" {r[i].strip()}" for i in shown_cols if i < len(r)) + reasons(r)
        sec = f" [{Path(ex.sections[j]).name}]" if ex.sections[j] else ""
        out.append(f"{v / total:6.1%} {run / total:6.1%} {key}{sec}:{extra}  {src[:110]}")
    # SASS: samples by opcode (without its modifiers)
    if src_col is not None and key_col is not None and "address" in ex.header[key_col].lower():
        by_op: dict[str, float] = defaultdict(float)
        for r in ex.rows:
            op = _opcode(r[src_col]) if src_col < len(r) else ""
            if op:
                by_op[op.split(".")[0]] += samples(r)
        out.append("")
        out.append("samples by opcode:")
        for op, v in sorted(by_op.items(), key=lambda kv: -kv[1])[:25]:
            if v <= 0:
                break
            out.append(f"{v / total:6.1%} {op}")
    return "\n".join(out)


_FUNC = re.compile(r"^\.text\.(\S+):\s*$")
_LINE = re.compile(r'^\s*//## File "([^"]+)", line (\d+)')
_INSN = re.compile(r"^\s*/\*([0-9a-f]{4,6})\*/\s+(.*?)\s*;?\s*$")


@dataclass
class Function:
    """One function of an ``nvdisasm -g`` listing: its name and, per instruction in address
    order, the offset, the source line ``(file, line)`` in force there and the text."""

    name: str
    offsets: list[int] = field(default_factory=list)
    lines: list[tuple[str, int] | None] = field(default_factory=list)
    texts: list[str] = field(default_factory=list)


def read_listing(lines: Sequence[str]) -> list[Function]:
    """The functions of an ``nvdisasm -g`` listing (``.text.NAME:`` opens one; a ``//## File
    "F", line N`` comment sets the line of the instructions after it)."""
    funcs: list[Function] = []
    line: tuple[str, int] | None = None
    for text in lines:
        m = _FUNC.match(text)
        if m:
            funcs.append(Function(m.group(1)))
            line = None
            continue
        if not funcs:
            continue
        m = _LINE.match(text)
        if m:
            line = (m.group(1), int(m.group(2)))
            continue
        m = _INSN.match(text)
        if m:
            f = funcs[-1]
            f.offsets.append(int(m.group(1), 16))
            f.lines.append(line)
            f.texts.append(m.group(2))
    return funcs


def match_function(ex: Export, funcs: Sequence[Function],
                   min_agree: float = 0.95) -> tuple[Function, float] | None:
    """The listing's function whose instructions are the export's: the same count and the
    largest share (at least ``min_agree``) of equal opcodes, address by address."""
    src_col = ex.column("source")
    if src_col is None:
        return None
    ops = [_opcode(r[src_col]) if src_col < len(r) else "" for r in ex.rows]
    best: tuple[Function, float] | None = None
    for f in funcs:
        if len(f.texts) != len(ops) or not ops:
            continue
        agree = sum(a == _opcode(b) for a, b in zip(ops, f.texts, strict=True)) / len(ops)
        if agree >= min_agree and (best is None or agree > best[1]):
            best = (f, agree)
    return best


def _source_text(path: str, line: int, cache: dict[str, list[str] | None]) -> str:
    """Line ``line`` of ``path`` (or of this repository's file of the same path below csrc/,
    where the build ran elsewhere); empty when neither can be read."""
    if path not in cache:
        cands = [Path(path)]
        if "/csrc/" in path:
            cands.append(Path(__file__).resolve().parents[1] / "csrc" / path.split("/csrc/")[-1])
        cache[path] = None
        for c in cands:
            try:
                cache[path] = c.read_text(errors="replace").splitlines()
                break
            except OSError:
                continue
    text = cache[path]
    return text[line - 1].strip() if text is not None and 0 < line <= len(text) else ""


def summarize_lines(ex: Export, func: Function, top: int = 40) -> str:
    """The export's samples summed by source line through ``func`` (the matched listing
    function): the ``top`` lines with their share, running share, instructions executed and
    three largest stall reasons, then their source text."""
    s_col = ex.column(SAMPLES)
    e_col = ex.column("instructions executed")
    assert s_col is not None
    stall_cols = ex.stall_columns()
    samples: dict[tuple[str, int] | None, float] = defaultdict(float)
    executed: dict[tuple[str, int] | None, float] = defaultdict(float)
    reasons: dict[tuple[str, int] | None, Counter[str]] = defaultdict(Counter)

    for r, line in zip(ex.rows, func.lines, strict=True):
        samples[line] += _value(r, s_col)
        executed[line] += _value(r, e_col)
        for i in stall_cols:
            reasons[line][ex.header[i][len("stall_"):]] += _value(r, i)
    total = sum(samples.values()) or 1.0
    cache: dict[str, list[str] | None] = {}
    out = [f"by source line ({func.name[:80]}; {len(samples)} lines; share, running share, "
           "instructions executed, top stall reasons, source):"]
    run = 0.0
    for line in sorted(samples, key=lambda k: -samples[k])[:top]:
        v = samples[line]
        if v <= 0:
            break
        run += v
        where = f"{Path(line[0]).name}:{line[1]}" if line else "?"
        why = ", ".join(f"{k} {c:,.0f}" for k, c in reasons[line].most_common(3) if c > 0)
        text = _source_text(*line, cache) if line else ""
        out.append(f"{v / total:6.1%} {run / total:6.1%} {where:24s} {executed[line]:>12,.0f}"
                   f"  [{why}]  {text[:90]}")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("export", type=Path, help="an ncu --page source --csv export")
    ap.add_argument("--top", type=int, default=40, help="rows to list (default 40)")
    ap.add_argument("--listing", type=Path, action="append", default=[],
                    help="nvdisasm -g output of the kernels' cubins (repeatable): adds the "
                         "samples by source line")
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
    if args.listing:
        funcs = [f for p in args.listing
                 for f in read_listing(p.read_text(errors="replace").splitlines())]
        found = match_function(ex, funcs)
        print("")
        if found is None:
            print(f"by source line: no function of {len(funcs)} in the listing has the "
                  f"export's {len(ex.rows)} instructions")
            return 3
        print(f"(listing function matched: {found[1]:.1%} of the opcodes equal)")
        print(summarize_lines(ex, found[0], args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
