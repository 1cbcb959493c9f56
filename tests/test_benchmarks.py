"""The benchmark machinery that decides what the report claims: candidate counts, the float64
reference of the exactness check, Flex blocks, the timing helper, a report run and the
README table generator."""

from __future__ import annotations

import json
import math
import random

import pytest
import torch

import crossdepth_ops as cdo
from benchmarks import (
    flex,
    inputs,
    measure,
    methods,
    readme_table,
    reference,
    render,
    report,
    summary,
)
from benchmarks.inputs import BenchInputs, WindowStats

from .helpers import brute_candidates, grid_from_cells

FAST = ["--repeats", "1", "--warmup", "1", "--min-time-s", "0", "--no-progress"]


@pytest.fixture(scope="module")
def seam_inputs() -> BenchInputs:
    """The report's paper problem: the rig turned so that the seam lies in a camera overlap."""
    return inputs.make_inputs("paper", "cpu", torch.float32, grid_backend="torch",
                              yaw_offset_deg=inputs.SEAM_YAW_DEG)


def _pairwise_counts(grid) -> torch.Tensor:
    """(T,) candidates per token by comparing every token pair's cells (docs/spec.md section
    3: same frame, |dv| <= r, circular |du| <= r, other image), in chunks of queries."""
    r, nt, nh = (grid.window - 1) // 2, grid.n_theta, grid.n_h
    cell, image = grid.cell, grid.image_id
    frame, row, col = cell // (nh * nt), (cell // nt) % nh, cell % nt
    counts = []
    for a in range(0, cell.numel(), 512):
        s = slice(a, a + 512)
        du = (col[s, None] - col[None, :]).remainder(nt)
        near = (du <= r) | (du >= nt - r)
        ok = (cell[s, None] >= 0) & (cell[None, :] >= 0) & (frame[s, None] == frame[None, :])
        ok &= ((row[s, None] - row[None, :]).abs() <= r) & near
        if grid.exclude_same_image:
            ok &= image[s, None] != image[None, :]
        counts.append(ok.sum(1))
    return torch.cat(counts)


def test_candidate_counts_match_a_pairwise_count_on_the_seam_rig(seam_inputs):
    counts = inputs.candidate_counts(seam_inputs.grid)
    assert torch.equal(counts, _pairwise_counts(seam_inputs.grid))
    assert counts.sum() > 0


@pytest.mark.parametrize("seed", range(4))
def test_candidate_counts_match_the_brute_force_on_small_grids(seed):
    """Windows wider than the grid (each column once), rows cut by the edge, several frames,
    invalid tokens, exclusion on and off: the counts are the brute force's list lengths."""
    rng = random.Random(seed)
    for _ in range(10):
        n_theta, n_h = rng.choice([1, 2, 3, 5, 8, 13]), rng.choice([1, 2, 4])
        window, n_frames = rng.choice([1, 3, 5, 7]), rng.choice([1, 2])
        n_cells = n_frames * n_h * n_theta
        n = rng.randint(1, 60)
        cell = [rng.randrange(n_cells) if rng.random() > 0.1 else -1 for _ in range(n)]
        grid = grid_from_cells(cell, [rng.randrange(3) for _ in range(n)], n_theta=n_theta,
                               n_h=n_h, window=window, n_frames=n_frames,
                               exclude_same_image=rng.random() < 0.7)
        expected = [len(c) for c in brute_candidates(grid)]
        assert inputs.candidate_counts(grid).tolist() == expected


def _small_problem(seed: int, n: int = 160) -> BenchInputs:
    """A BenchInputs on a random small grid (float64 q, k, v), for the brute-force oracle."""
    gen = torch.Generator().manual_seed(seed)
    cell = torch.randint(0, 2 * 3 * 10, (n,), generator=gen)
    cell[::17] = -1
    image = torch.randint(0, 3, (n,), generator=gen)
    grid = grid_from_cells(cell, image, n_theta=10, n_h=3, window=5, n_frames=2)
    q, k, v, grad_out = (torch.randn(n, 2, 8, generator=gen, dtype=torch.float64)
                         for _ in range(4))
    counts = inputs.candidate_counts(grid)
    stats = WindowStats(n, int((cell >= 0).sum()), int(counts.sum()), 0.0, 0, 0, 0.0)
    return BenchInputs(config="paper", n_frames=2, device=torch.device("cpu"),
                       dtype=torch.float64, points=torch.zeros(n, 3), image_id=image,
                       frame_id=grid.frame_id, grid=grid, q=q, k=k, v=v, grad_out=grad_out,
                       counts=counts, stats=stats)


def _dense_attention(inp: BenchInputs) -> tuple[torch.Tensor, ...]:
    """out, dq, dk, dv of a dense float64 attention masked by the brute-force candidates."""
    t = inp.n_tokens
    mask = torch.zeros(t, t, dtype=torch.bool)
    for i, cands in enumerate(brute_candidates(inp.grid)):
        mask[i, cands] = True
    q, k, v = (x.clone().requires_grad_() for x in (inp.q, inp.k, inp.v))
    s = torch.einsum("thc,shc->hts", q, k) * inp.scale
    p = torch.softmax(s.masked_fill(~mask, -1e300), dim=-1) * mask  # empty rows: zeros
    out = torch.einsum("hts,shc->thc", p, v)
    return (out.detach(), *torch.autograd.grad(out, (q, k, v), inp.grad_out))


@pytest.mark.parametrize("seed", range(3))
def test_reference_equals_a_dense_brute_force_attention(seed):
    """Every token sampled (as a key: every token with candidates): out, dq, dk, dv of the
    reference equal autograd through a dense float64 attention whose mask comes from the
    brute-force candidate lists."""
    inp = _small_problem(seed)
    t = inp.n_tokens
    got = reference.compute(inp, n_queries=t, n_keys=t, n_empty=t)
    assert got.counts_agree and got.seam_pairs > 0
    assert torch.equal(got.queries, torch.arange(t))
    assert torch.equal(got.keys, (inp.counts > 0).nonzero().flatten())  # keys with candidates
    out, dq, dk, dv = _dense_attention(inp)
    for name, mine, ref in (("out", got.out, out), ("dq", got.dq, dq),
                            ("dk", got.dk, dk[got.keys]), ("dv", got.dv, dv[got.keys])):
        assert torch.allclose(mine, ref, rtol=1e-10, atol=1e-12), name


def test_the_check_sees_a_missing_angular_wrap_on_the_seam_rig(seam_inputs):
    """Attention on the same cells in a grid wider by 2r columns, where columns 0 and
    n_theta - 1 are no longer neighbours (a backend that clamps instead of wrapping), is far
    from the reference; the right attention is within the fp32 tolerance."""
    ref = reference.compute(seam_inputs)
    assert ref.counts_agree and ref.seam_pairs > 0
    qkv = (seam_inputs.q, seam_inputs.k, seam_inputs.v)
    grid = seam_inputs.grid
    out = cdo.windowed_attention(*qkv, grid, backend="torch")
    assert ref.diffs("fwd", out)["out"] < 1e-5
    nt, nh, r = grid.n_theta, grid.n_h, (grid.window - 1) // 2
    cell = grid.cell
    wide = torch.where(cell >= 0, cell // nt * (nt + 2 * r) + cell % nt, -1)
    unwrapped = grid_from_cells(wide, grid.image_id, n_theta=nt + 2 * r, n_h=nh,
                                window=grid.window, n_frames=grid.n_frames)
    wrong = cdo.windowed_attention(*qkv, unwrapped, backend="torch")
    assert ref.diffs("fwd", wrong)["out"] > 100 * summary.tolerance("fp32")


def test_flex_blocks_from_offsets_cover_every_pair(seam_inputs):
    grid = seam_inputs.grid
    block = 128
    t = grid.n_tokens
    t_pad = -(-t // block) * block
    kv_num, kv_idx = flex.kv_blocks_from_offsets(grid, t_pad, block)
    covered = set()
    for qb in range(kv_num.shape[0]):
        covered.update((qb, int(kb)) for kb in kv_idx[qb, : int(kv_num[qb])])
    position = torch.empty_like(grid.order)
    position[grid.order] = torch.arange(t)
    nbr_offsets, nbr_index = cdo.window_neighbors(grid, backend="torch")
    query = torch.repeat_interleave(torch.arange(t), nbr_offsets.diff())
    needed = set(zip((position[query] // block).tolist(),
                     (position[nbr_index] // block).tolist()))
    assert needed and needed <= covered
    # The blocks are a sparse subset, not everything.
    assert len(covered) < (t_pad // block) ** 2 / 2


def _card_dir(root):
    (folder,) = [p for p in root.iterdir() if p.is_dir()]
    return folder


def test_report_checks_every_exact_method_and_saves_on_request(tmp_path):
    out, saved = tmp_path / "out", tmp_path / "results"
    code = report.main(["--device", "cpu", "--configs", "paper", "--methods",
                        "ours[torch],ours[cuda],sdpa_masked", "--out", str(out),
                        "--save", str(saved), *FAST])
    assert code == 0
    folder = _card_dir(out)
    assert sorted(p.name for p in folder.iterdir()) == sorted(render.REPORT_FILES)
    assert sorted(p.name for p in _card_dir(saved).iterdir()) == sorted(render.REPORT_FILES)
    assert not (out / report.PARTIAL_NAME).exists()  # removed once the run finished
    result = json.loads((folder / "report.json").read_text())
    meta = result["meta"]
    assert meta["exactness"]["verdict"] == "passed"
    assert meta["references"]["paper"]["seam_pairs"] > 0
    assert meta["neighbor_checks"] == {"paper": "agree"}
    checked = [r for r in result["rows"] if r["pass"] in ("fwd", "fwd+bwd", "pipeline")]
    assert {r["method"] for r in checked} == {"ours[torch]", "sdpa_masked"}
    for r in checked:
        # against the float64 reference, never against itself: fp32 differs a little
        assert r["check_ref"] == reference.NAME and 0 < r["max_rel_diff"] < 1e-5, r
    # a backend that cannot run on CPU tensors: no rows, one line
    assert all(r["method"] != "ours[cuda]" for r in result["rows"])
    md = (folder / "report.md").read_text()
    assert md.count(meta["unavailable"]["ours[cuda]"]) == 1


def test_report_fails_when_an_exact_method_errors_or_is_wrong(tmp_path, monkeypatch):
    def broken(self, *args):
        raise RuntimeError("kernel exploded")

    real = methods.PaddedGather.forward
    monkeypatch.setattr(methods.MaskedSDPA, "forward", broken)
    monkeypatch.setattr(methods.PaddedGather, "forward",
                        lambda self, *args: real(self, *args) * 1.01)
    code = report.main(["--device", "cpu", "--configs", "paper", "--methods",
                        "ours[torch],sdpa_masked,padded_gather", "--out", str(tmp_path), *FAST])
    assert code == 1
    result = json.loads((_card_dir(tmp_path) / "report.json").read_text())
    verdict = result["meta"]["exactness"]
    assert verdict["verdict"] == "FAILED"
    failures = "\n".join(verdict["failures"])
    assert "sdpa_masked paper fwd: RuntimeError: kernel exploded" in failures
    assert "padded_gather paper fwd: relative difference 1.0e-02" in failures
    assert "ours[torch]" not in failures
    assert "FAILED sdpa_masked paper fwd" in "\n".join(result["headline"])


def test_report_budget_skips_the_remaining_rows_and_still_writes(tmp_path):
    code = report.main(["--device", "cpu", "--configs", "paper", "--methods",
                        "ours[torch],sdpa_masked", "--budget-s", "1e-9", "--out",
                        str(tmp_path), *FAST])
    assert code == 0
    rows = json.loads((_card_dir(tmp_path) / "report.json").read_text())["rows"]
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
        report.main(["--device", "cpu", "--configs", "paper", "--methods", "ours[torch]",
                     "--out", str(tmp_path), *FAST])
    partial = tmp_path / report.PARTIAL_NAME
    data = json.loads(partial.read_text())
    assert data["meta"]["partial"] is True
    assert [(r["method"], r["pass"], r["status"]) for r in data["rows"]] == [
        ("ours[torch]", "grid", "ok"), ("ours[torch]", "fwd", "ok")]
    monkeypatch.undo()
    assert report.main(["--from-json", str(partial), "--out", str(tmp_path / "r")]) == 0
    rendered = json.loads((_card_dir(tmp_path / "r") / "report.json").read_text())
    assert len(rendered["rows"]) == 2 and "partial" not in rendered["meta"]


def _fwd_row(method: str, **fields) -> dict:
    """A finished exact bf16 forward row of a results file (4x unless `fields` say otherwise)."""
    return {"config": "4x", "n_frames": 1, "method": method, "exact": True, "pass": "fwd",
            "dtype": "bf16", "status": "ok", "time_s": 1e-3, "n_tokens": 10, "pairs": 20,
            "mean_candidates": 2.0, "max_candidates": 3, "k_max": 2, "peak_bytes": 1024,
            **fields}


def _result(date: str, rows: list[dict], card: str = "test card") -> dict:
    return {"meta": {"device": "cuda", "card": card, "date": date, "dtype": "bf16",
                     "heads": 8, "head_dim": 48, "command": f"run at {date}"},
            "rows": rows}


def test_from_json_merges_newer_rows_into_the_card_folder(tmp_path):
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps(_result("2026-12-22-084736", [
        _fwd_row("ours[torch]", config="paper", time_s=2e-3),
        _fwd_row("sdpa_masked", config="paper", time_s=5e-3)])))
    new.write_text(json.dumps(_result("2026-12-22-112519", [
        _fwd_row("ours[torch]", config="paper", time_s=1e-3),
        _fwd_row("sdpa_masked", config="paper", status="skipped", reason="budget")])))
    before = old.read_text()
    report.main(["--from-json", str(old), str(new), "--out", str(tmp_path / "out")])
    folder = tmp_path / "out" / "cuda_test-card"
    merged = json.loads((folder / "report.json").read_text())
    assert old.read_text() == before
    assert [(r["method"], r["time_s"]) for r in merged["rows"]] == [
        ("ours[torch]", 1e-3), ("sdpa_masked", 5e-3)]  # a skipped row never replaces a run
    assert merged["meta"]["commands"] == ["run at 2026-12-22-084736", "run at 2026-12-22-112519"]
    assert merged["meta"]["date"] == "2026-12-22-112519"


def test_a_wrong_exact_method_is_flagged_in_the_table_and_the_headline():
    def row(method, diff):
        return _fwd_row(method, max_rel_diff=diff, check_ref=reference.NAME)

    rows = [row("ours[torch]", 4e-3), row("ours[cuda]", 3e-3), row("sdpa_masked", 2.7),
            row("flex_exact", math.inf), _fwd_row("padded_gather")]
    result = _result("2026-12-22-084736", rows)
    report.finish(result)
    assert [r.get("check_ok") for r in rows] == [True, True, False, False, None]
    table = report.markdown_table(rows)
    assert table.count("MISMATCH") == 2 and "2.7e+00 MISMATCH" in table
    verdict = result["meta"]["exactness"]
    assert verdict["verdict"] == "FAILED" and verdict["checked"] == 2
    assert verdict["unchecked"] == ["padded_gather 4x fwd"]
    text = "\n".join(result["headline"])
    assert "FAILED sdpa_masked 4x fwd: relative difference 2.7e+00" in text
    assert "FAILED flex_exact 4x fwd" in text
    assert "2 checks within tolerance, largest relative difference 4.00e-03" in text


class FakeClock:
    """A clock that only moves when the timed function runs: each call takes ``step`` s."""

    def __init__(self, step: float) -> None:
        self.now, self.step, self.calls = 0.0, step, 0

    def __call__(self) -> float:
        return self.now

    def fn(self) -> None:
        self.calls += 1
        self.now += self.step


@pytest.mark.parametrize(("kwargs", "timed"), [
    ({}, 3),
    ({"min_total_s": 20 * 2**-10}, 20),  # autorange: 20 calls of 2^-10 s fill the minimum
    ({"min_total_s": 1.0, "max_repeats": 7}, 7),  # capped
    ({"min_total_s": 1.0, "max_total_s": 5 * 2**-10}, 5),  # the total's limit wins
    ({"max_total_s": 1e-6}, 1),  # at least one
])
def test_time_callable_repeat_counts_with_an_injected_clock(kwargs, timed):
    clock = FakeClock(2**-10)
    t = measure.time_callable(clock.fn, torch.device("cpu"), repeats=3, warmup=1, clock=clock,
                              **kwargs)
    assert len(t.times) == timed and clock.calls == 1 + timed
    assert t.times == [2**-10] * timed and t.first_call == 2**-10 and t.median == 2**-10


def test_time_callable_stops_warming_up_slow_calls_and_uses_a_given_first_call():
    clock = FakeClock(2.0)
    t = measure.time_callable(clock.fn, torch.device("cpu"), repeats=2, warmup=5, clock=clock)
    assert clock.calls == 2 + 2  # the warm-up stops after two calls of over a second
    assert t.first_call == 2.0
    clock = FakeClock(0.5)
    t = measure.time_callable(clock.fn, torch.device("cpu"), repeats=2, warmup=0, clock=clock,
                              first_call=9.0)
    assert clock.calls == 2 and t.first_call == 9.0
    with pytest.raises(ValueError, match="warmup"):
        measure.time_callable(clock.fn, torch.device("cpu"), repeats=1, warmup=0, clock=clock)


def _write_card(root, name: str, card: str, rows: list[dict], verdict: str) -> None:
    folder = root / name
    folder.mkdir(parents=True)
    data = _result("2026-12-24-004058", rows, card=card)
    data["meta"]["exactness"] = {"verdict": verdict}
    (folder / "report.json").write_text(json.dumps(data))


def test_readme_table_replaces_the_marked_block(tmp_path, capsys):
    results = tmp_path / "benchmarks" / "results"

    def rows(config, ours, dense):
        both = dict(config=config, n_tokens=92160, **{"pass": "fwd+bwd"})
        return [_fwd_row("ours[cuda]", config=config, n_tokens=92160, time_s=ours / 4),
                _fwd_row("ours[cuda]", time_s=ours, **both),
                _fwd_row("ours[torch]", time_s=ours * 10, **both),
                _fwd_row("sdpa_dense_auto", time_s=dense, **both)]

    _write_card(results, "cuda_nvidia-h200", "NVIDIA H200", rows("4x", 2e-3, 0.12), "passed")
    _write_card(results, "cpu_amd-epyc", "AMD EPYC", rows("paper", 0.01, 1.0), "not checked")
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{readme_table.START}\nold table\n"
                      f"{readme_table.END}\nafter\n")
    argv = ["--results", str(results), "--readme", str(readme), "--write"]
    assert readme_table.main(argv) == 0
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n") and text.endswith("after\n")
    assert "old table" not in text
    block = text.split(readme_table.START)[1].split(readme_table.END)[0].strip().splitlines()
    assert block[0] == readme_table.HEAD and len(block) == 4
    assert block[2].startswith("| [NVIDIA H200](benchmarks/results/cuda_nvidia-h200/report.md)")
    assert "| 4x | 92,160 | cuda | 0.5 | 2 | 120 | 60.0x | passed |" in block[2]
    assert "| paper | 92,160 | cuda | 2.5 | 10 | 1,000 | 100.0x | not checked |" in block[3]
    assert readme_table.main(argv) == 0  # a second run changes nothing
    assert readme.read_text() == text
    assert "unchanged" in capsys.readouterr().out
    readme.write_text("no markers\n")
    with pytest.raises(SystemExit, match="perf-table:start"):
        readme_table.main(argv)


def test_masked_sdpa_split_by_query_rows_gives_the_same_attention(seam_inputs, monkeypatch):
    """Masks above MASK_CHUNK elements are split into several SDPA calls (on CUDA a single
    mask past 2^32 elements gives wrong rows); the split changes no output."""
    method = methods.MaskedSDPA()
    whole = methods.run_pass(method, seam_inputs, "fwd+bwd", method.prepare(seam_inputs))()
    monkeypatch.setattr(methods, "MASK_CHUNK", 1000 * seam_inputs.n_tokens)
    state = method.prepare(seam_inputs)
    assert [m.shape[2] for m in state[0]] == [1000] * 5 + [seam_inputs.n_tokens - 5000]
    split = methods.run_pass(method, seam_inputs, "fwd+bwd", state)()
    for a, b in zip(whole, split, strict=True):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    assert reference.compute(seam_inputs).diffs("fwd+bwd", split)["dk"] < 1e-5
