"""scripts/deal_shards.py: test ids dealt to pytest shards by recorded durations."""

from __future__ import annotations

import importlib.util
import itertools
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_PATH = ROOT / "scripts" / "deal_shards.py"
_spec = importlib.util.spec_from_file_location("deal_shards", _PATH)
ds = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ds)


def _xml(path: Path, cases: list[tuple[str, str, float]]) -> Path:
    body = "".join(f'<testcase classname="{c}" name="{n}" time="{t}"/>' for c, n, t in cases)
    path.write_text(f'<testsuites><testsuite name="pytest">{body}</testsuite></testsuites>')
    return path


def test_recorded_durations_maps_cases_to_ids_and_keeps_the_longest(tmp_path):
    a = _xml(tmp_path / "a.xml", [("tests.test_x", "test_a[1]", 2.0), ("tests.test_x", "t", 1.0)])
    b = _xml(tmp_path / "b.xml", [("tests.test_x", "test_a[1]", 5.0)])
    bad = tmp_path / "bad.xml"
    bad.write_text("<not xml")
    got = ds.recorded_durations([a, b, bad, tmp_path / "missing.xml"])
    assert got == {"tests/test_x.py::test_a[1]": 5.0, "tests/test_x.py::t": 1.0}


def test_deal_is_a_partition_in_input_order_and_balances_better_than_round_robin():
    # two long tests next to each other: round-robin puts them in different shards only by luck
    ids = [f"t{i}" for i in range(10)]
    dur = {"t0": 50.0, "t2": 50.0, **{f"t{i}": 1.0 for i in (1, 3, 4, 5, 6, 7, 8, 9)}}
    shards = ds.deal(ids, 2, dur)
    assert sorted(itertools.chain(*shards)) == sorted(ids)
    for s in shards:
        assert s == [i for i in ids if i in s]  # input order kept
    totals = [sum(dur[i] for i in s) for s in shards]
    rr = [sum(dur[i] for i in ids[k::2]) for k in range(2)]  # round-robin: 103 against 5
    assert max(totals) - min(totals) <= 1.0 < max(rr) - min(rr)


def test_deal_counts_unknown_ids_as_the_median_and_is_deterministic():
    ids = ["a", "b", "c", "d", "new1", "new2"]
    dur = {"a": 10.0, "b": 10.0, "c": 2.0, "d": 2.0}  # median 6 for the two unknown ones
    shards = ds.deal(ids, 2, dur)
    assert shards == ds.deal(ids, 2, dur)
    assert [sorted(s) for s in shards] == [["a", "c", "new1"], ["b", "d", "new2"]]
    assert ds.deal(ids, 1, {}) == [ids]
    with pytest.raises(ValueError, match="shards must be >= 1"):
        ds.deal(ids, 0, dur)


def test_command_line_prints_one_shard(tmp_path):
    cases = [("tests.t", "a", 9.0), ("tests.t", "b", 1.0), ("tests.t", "c", 8.0)]
    x = _xml(tmp_path / "r.xml", cases)
    ids = "tests/t.py::a\ntests/t.py::b\ntests/t.py::c\n"
    out = [
        subprocess.run([sys.executable, str(_PATH), "--shards", "2", "--index", str(i), str(x)],
                       input=ids, capture_output=True, text=True, check=True).stdout.split()
        for i in range(2)
    ]
    assert out == [["tests/t.py::a"], ["tests/t.py::b", "tests/t.py::c"]]
    bad = subprocess.run([sys.executable, str(_PATH), "--shards", "2", "--index", "2"],
                         input=ids, capture_output=True, text=True, check=False)
    assert bad.returncode != 0 and "--index must be in [0, 2)" in bad.stderr
