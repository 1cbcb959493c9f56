"""The README's performance table, generated from the committed reports in benchmarks/results.

    python -m benchmarks.readme_table [--results DIR] [--readme FILE] [--write]

Prints a markdown table with one line per card and config: our fastest backend's forward
and forward+backward, dense SDPA's forward+backward (the faster of its two kernels) and the
speed-up, and the card's exactness verdict. ``--write`` replaces what lies between the
README's markers ``<!-- perf-table:start -->`` and ``<!-- perf-table:end -->`` with it.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
START = "<!-- perf-table:start -->"
END = "<!-- perf-table:end -->"
CONFIGS = ("paper", "2x", "4x", "1M")  # the table's configs, in this order, where present
HEAD = ("| card | config | tokens | ours | fwd [ms] | fwd+bwd [ms] | dense SDPA fwd+bwd [ms] "
        "| speed-up vs dense | exactness |")


def _ms(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    value = seconds * 1e3
    return f"{value:.3g}" if value < 100 else f"{value:,.0f}"


def _best(rows: list[dict[str, Any]], config: str, pass_: str, prefix: str
          ) -> dict[str, Any] | None:
    found = [r for r in rows if r["config"] == config and r["pass"] == pass_
             and r["method"].startswith(prefix) and r.get("status") == "ok"]
    return min(found, key=lambda r: r["time_s"]) if found else None


def card_lines(folder: Path, base: Path) -> list[str]:
    """The table lines of one card's ``report.json`` (none when ours did not run there);
    the card links to its report.md, relative to the folder ``base`` of the README."""
    data = json.loads((folder / "report.json").read_text())
    meta, rows = data["meta"], data["rows"]
    link = Path(os.path.relpath(folder / "report.md", base)).as_posix()
    date = str(meta.get("date", ""))[:10]
    card = f"[{meta.get('card', folder.name)}]({link}) ({meta.get('dtype')}, {date})"
    verdict = (meta.get("exactness") or {}).get("verdict", "not checked")
    lines = []
    for config in CONFIGS:
        both = _best(rows, config, "fwd+bwd", "ours[")
        fwd = _best(rows, config, "fwd", "ours[")
        ours = both or fwd
        if ours is None:
            continue
        dense = _best(rows, config, "fwd+bwd", "sdpa_dense")
        ratio = (f"{dense['time_s'] / both['time_s']:.1f}x" if dense and both else "-")
        same = fwd if fwd is not None and fwd["method"] == ours["method"] else None
        cells = [card, config, f"{ours['n_tokens']:,}", ours["method"][5:-1],
                 _ms(same["time_s"] if same else None), _ms(both["time_s"] if both else None),
                 _ms(dense["time_s"] if dense else None), ratio, verdict]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def table(results: Path, base: Path = ROOT) -> str:
    """The performance table of every card folder under ``results`` (CUDA cards first),
    its links relative to ``base``."""
    folders = sorted((p.parent for p in results.glob("*/report.json")),
                     key=lambda p: (not p.name.startswith("cuda_"), p.name))
    lines = [line for folder in folders for line in card_lines(folder, base)]
    if not lines:
        raise SystemExit(f"--results: no report.json with rows of ours under {results}")
    return "\n".join([HEAD, "|" + "---|" * (HEAD.count("|") - 1), *lines])


def replace_block(text: str, block: str, name: str = "README") -> str:
    """``text`` with what lies between START and END replaced by ``block``."""
    if text.count(START) != 1 or text.count(END) != 1 or text.index(START) > text.index(END):
        raise SystemExit(f"{name}: expected one {START!r} followed by one {END!r}")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{block}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.readme_table",
                                description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results",
                   help="folder of the card folders (default: benchmarks/results)")
    p.add_argument("--readme", type=Path, default=ROOT / "README.md",
                   help="the file whose marked block --write replaces (default: README.md)")
    p.add_argument("--write", action="store_true",
                   help="replace the block between the README's perf-table markers")
    args = p.parse_args(argv)
    block = table(args.results, args.readme.resolve().parent)
    print(block)
    if args.write:
        text = args.readme.read_text()
        new = replace_block(text, block, str(args.readme))
        if new != text:
            args.readme.write_text(new)
        print(f"{'updated' if new != text else 'unchanged'}: {args.readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
