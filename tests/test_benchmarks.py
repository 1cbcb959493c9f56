"""The benchmark helpers that decide what the report compares: counts, Flex blocks, a run."""

from __future__ import annotations

import json
import time

import pytest
import torch

import crossdepth_ops as cdo
from benchmarks import common, report
from crossdepth_ops.rigs import make_rig


@pytest.fixture(scope="module")
def paper_grid():
    points, image_id, frame_id = make_rig("paper").packed()
    return cdo.build_grid(points, image_id, frame_id=frame_id, backend="torch")


def test_candidate_counts_match_window_neighbors(paper_grid):
    nbr_offsets, _ = cdo.window_neighbors(paper_grid, backend="torch")
    counts = common.candidate_counts(paper_grid)
    assert torch.equal(counts.to(torch.int64), nbr_offsets.diff())
    assert counts.sum() > 0


def test_flex_blocks_from_offsets_cover_every_pair(paper_grid):
    block = 128
    t = paper_grid.n_tokens
    t_pad = -(-t // block) * block
    kv_num, kv_idx = common.kv_blocks_from_offsets(paper_grid, t_pad, block)
    covered = set()
    for qb in range(kv_num.shape[0]):
        covered.update((qb, int(kb)) for kb in kv_idx[qb, : int(kv_num[qb])])
    position = torch.empty_like(paper_grid.order)
    position[paper_grid.order] = torch.arange(t)
    nbr_offsets, nbr_index = cdo.window_neighbors(paper_grid, backend="torch")
    query = torch.repeat_interleave(torch.arange(t), nbr_offsets.diff())
    needed = set(zip((position[query] // block).tolist(),
                     (position[nbr_index] // block).tolist()))
    assert needed and needed <= covered
    # The blocks are a sparse subset, not everything.
    assert len(covered) < (t_pad // block) ** 2 / 2


def test_report_runs_on_cpu_and_exact_methods_agree(tmp_path):
    code = report.main([
        "--device", "cpu", "--configs", "paper", "--repeats", "1", "--warmup", "1",
        "--methods", "ours[torch],sdpa_masked", "--out", str(tmp_path), "--no-progress",
    ])
    assert code in (0, None)
    (path,) = tmp_path.glob("report_cpu_*.json")
    result = json.loads(path.read_text())
    rows = [r for r in result["rows"] if r.get("time_s") is not None]
    assert {r["method"] for r in rows} >= {"ours[torch]", "sdpa_masked"}
    assert list(tmp_path.glob("*_time.png")) and list(tmp_path.glob("*.md"))
    assert not (tmp_path / report.PARTIAL_NAME).exists()  # removed once the run finished
    diffs = [r["max_rel_diff"] for r in rows if isinstance(r.get("max_rel_diff"), float)]
    assert diffs and max(diffs) < 1e-5


def test_report_budget_skips_the_remaining_rows_and_still_writes(tmp_path):
    code = report.main([
        "--device", "cpu", "--configs", "paper", "--repeats", "1", "--warmup", "1",
        "--methods", "ours[torch],sdpa_masked", "--budget-s", "1e-9", "--out", str(tmp_path),
        "--no-progress",
    ])
    assert code in (0, None)
    (path,) = tmp_path.glob("report_cpu_*.json")
    rows = json.loads(path.read_text())["rows"]
    assert rows and all(r["status"] == "skipped" for r in rows)
    assert all("--budget-s" in r["reason"] for r in rows)


def test_report_stopped_midway_leaves_its_rows_for_from_json(tmp_path, monkeypatch):
    calls = []
    run_row = report.Runner._run_row

    def stop_at_third_row(self, *args, **kwargs):
        calls.append(args[1].name)
        if len(calls) == 3:
            raise KeyboardInterrupt  # what a time limit's signal does to the run
        return run_row(self, *args, **kwargs)

    monkeypatch.setattr(report.Runner, "_run_row", stop_at_third_row)
    with pytest.raises(KeyboardInterrupt):
        report.main([
            "--device", "cpu", "--configs", "paper", "--repeats", "1", "--warmup", "1",
            "--methods", "ours[torch]", "--out", str(tmp_path), "--no-progress",
        ])
    partial = tmp_path / report.PARTIAL_NAME
    data = json.loads(partial.read_text())
    assert data["meta"]["partial"] is True
    assert [(r["method"], r["pass"], r["status"]) for r in data["rows"]] == [
        ("ours[torch]", "grid", "ok"), ("ours[torch]", "fwd", "ok")]
    monkeypatch.undo()
    assert report.main(["--from-json", str(partial), "--out", str(tmp_path / "r")]) == 0
    (path,) = (tmp_path / "r").glob("report_cpu_*.json")
    assert len(json.loads(path.read_text())["rows"]) == 2


def _fwd_row(method: str, **fields) -> dict:
    """A finished exact bf16 forward row of a results file (4x unless `fields` say otherwise)."""
    return {"config": "4x", "n_frames": 1, "method": method, "exact": True, "pass": "fwd",
            "dtype": "bf16", "status": "ok", "time_s": 1e-3, "n_tokens": 10, "pairs": 20,
            "mean_candidates": 2.0, "max_candidates": 3, "k_max": 2, "peak_bytes": 1024,
            **fields}


def test_from_json_merge_is_named_after_its_newest_source(tmp_path):
    """Merging an older results file with newer ones writes a new file (the newest source's
    date, "_merged"), leaves the sources as they were, and keeps the newer rows."""
    def result(date, time_s):
        return {"meta": {"device": "cpu", "card": "test card", "date": date, "dtype": "bf16",
                         "heads": 8, "head_dim": 48, "command": f"run at {date}"},
                "rows": [_fwd_row("ours[torch]", config="paper", time_s=time_s)]}
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps(result("2026-12-22-084736", 2e-3)))
    new.write_text(json.dumps(result("2026-12-22-112519", 1e-3)))
    before = old.read_text()
    assert report.main(["--from-json", str(old), str(new), "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("report_*_merged.json")
    assert path.name == "report_cpu_test-card_20261222112519_merged.json"
    assert old.read_text() == before
    merged = json.loads(path.read_text())
    assert [r["time_s"] for r in merged["rows"]] == [1e-3]
    assert merged["meta"]["commands"] == ["run at 2026-12-22-084736", "run at 2026-12-22-112519"]


def test_a_wrong_exact_method_is_flagged_in_the_table_and_the_headline():
    def row(method, diff, ref="ours[torch]"):
        return _fwd_row(method, max_rel_diff=diff, check_ref=ref)

    rows = [row("ours[torch]", 0.0, ref="ours[torch]"), row("ours[cuda]", 3e-5),
            row("sdpa_masked", 2.7)]
    result = {"meta": {"dtype": "bf16", "card": "test", "heads": 8, "head_dim": 48},
              "rows": rows}
    report.finish(result)
    assert [r.get("check_ok") for r in rows] == [None, True, False]
    table = report.markdown_table(rows)
    assert table.count("MISMATCH") == 1 and "2.7e+00 MISMATCH" in table
    text = "\n".join(result["headline"])
    assert "1 of 2 checks MISMATCH" in text and "sdpa_masked 4x fwd 2.7e+00" in text
    assert "1 checks within tolerance, largest relative difference 3.00e-05" in text


def test_time_callable_gives_fast_calls_more_repeats_within_the_caps():
    cpu = torch.device("cpu")
    calls = []

    def fn() -> None:
        calls.append(None)
        end = time.perf_counter() + 1e-3
        while time.perf_counter() < end:
            pass

    plain = common.time_callable(fn, cpu, repeats=3, warmup=1)
    assert len(plain.times) == 3
    ranged = common.time_callable(fn, cpu, repeats=3, warmup=1, min_total_s=0.02)
    assert 10 <= len(ranged.times) <= 20  # about 0.02 s / 1 ms calls
    capped = common.time_callable(fn, cpu, repeats=3, warmup=1, min_total_s=1.0, max_repeats=7)
    assert len(capped.times) == 7
    limited = common.time_callable(fn, cpu, repeats=3, warmup=1, min_total_s=1.0,
                                   max_total_s=0.005)
    assert 1 <= len(limited.times) <= 5
    assert len(calls) == (1 + 3) + (1 + len(ranged.times)) + (1 + 7) + (1 + len(limited.times))
