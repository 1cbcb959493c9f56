"""Deal test ids to N pytest runs (shards) so that their recorded durations balance.

Reads test ids, one a line, on stdin, and prints shard INDEX's ids. Each id's duration is the
longest recorded for it in the JUnit XML files given (scripts/device_run.sh writes one per
pytest run under benchmarks/results/); ids never recorded count as the median of the known
ones. The ids go longest first to the shard with the least total so far (ties to the lower
shard): the classic longest-processing-time rule, deterministic for the same inputs, so every
shard process computes the same split. Printed in their input order.

    python3 scripts/deal_shards.py --shards 2 --index 0 benchmarks/results/*/tests*.xml < ids

Why: on an NVIDIA H200 (2026-12-22 13:20 UTC) the round-robin deal of device_run.sh gave one
shard 149 tests in 297 s and the other 77 tests in its whole 330 s.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path


def recorded_durations(xml_files: Iterable[Path]) -> dict[str, float]:
    """{test id: longest recorded seconds} from JUnit XML files (unreadable files skipped).

    A testcase's id is its classname as a path ("tests.test_x" -> "tests/test_x.py"), "::"
    and its name, which is how pytest prints ids collected from the repository root.
    """
    out: dict[str, float] = {}
    for f in xml_files:
        try:
            root = ET.parse(f).getroot()
        except (ET.ParseError, OSError):
            continue
        for tc in root.iter("testcase"):
            cls, name, t = tc.get("classname"), tc.get("name"), tc.get("time")
            if not cls or not name or t is None:
                continue
            tid = cls.replace(".", "/") + ".py::" + name
            try:
                secs = float(t)
            except ValueError:
                continue
            out[tid] = max(out.get(tid, 0.0), secs)
    return out


def deal(ids: Sequence[str], shards: int, durations: dict[str, float]) -> list[list[str]]:
    """ids split into `shards` lists with balanced summed durations (see the module
    docstring); each list keeps the input order. Every id lands in exactly one list."""
    if shards < 1:
        raise ValueError(f"shards must be >= 1, got {shards}")
    known = [durations[i] for i in ids if i in durations]
    default = statistics.median(known) if known else 1.0
    cost = {i: durations.get(i, default) for i in ids}
    totals = [0.0] * shards
    where: dict[str, int] = {}
    # longest first; ties in input order (sorted is stable)
    for i in sorted(ids, key=lambda x: -cost[x]):
        s = min(range(shards), key=lambda k: (totals[k], k))
        where[i] = s
        totals[s] += cost[i]
    return [[i for i in ids if where[i] == s] for s in range(shards)]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", type=int, required=True)
    p.add_argument("--index", type=int, required=True)
    p.add_argument("xml", nargs="*", type=Path, help="JUnit XML files with recorded times")
    a = p.parse_args(argv)
    if not 0 <= a.index < a.shards:
        p.error(f"--index must be in [0, {a.shards}), got {a.index}")
    ids = list(dict.fromkeys(line.strip() for line in sys.stdin if line.strip()))
    for tid in deal(ids, a.shards, recorded_durations(a.xml))[a.index]:
        print(tid)
    return 0


if __name__ == "__main__":
    sys.exit(main())
