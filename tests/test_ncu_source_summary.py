"""scripts/ncu_source_summary.py: the stall samples of an ncu source-page export, summed and
ranked (a synthetic export in the layout ncu writes: messages, a header, data rows)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("ncu_source_summary",
                                               ROOT / "scripts" / "ncu_source_summary.py")
ns = importlib.util.module_from_spec(_spec)
sys.modules["ncu_source_summary"] = ns  # dataclasses look their module up there
_spec.loader.exec_module(ns)

SASS = ("==PROF== Connected to process\n"
        '"# Address","Source","Warp Stall Sampling (All Samples)",'
        '"Warp Stall Sampling (Not-issued Samples)","Instructions Executed"\n') + """\
"00007f00","LDG.E.128 R4, desc[UR4][R2.64]","1,200","1,100","400"
"00007f10","@P0 BAR.SYNC.DEFER_BLOCKING 0x0","300","290","100"
"00007f20","HMMA.16816.F32.BF16 R8, R12, R14, R8","450","200","900"
"00007f30","LDG.E R6, desc[UR4][R2.64+0x10]","50","40","400"
"00007f40","EXIT","0","0","1"
"""

CUDA = """"# Line","Source","Warp Stall Sampling (All Samples)","Instructions Executed"
"File Path: /repo/csrc/cuda/tile.cuh"
"257","  while (idx >= start[j + 1]) ++j;","30","60"
"520","    const int64_t p = window_position(idx, begin, start);","70","20"
"File Path: /repo/csrc/cuda/tiled_bwd.cuh"
"# Line","Source","Warp Stall Sampling (All Samples)","Instructions Executed"
"275","        stage_chunk_rows_direct<scalar_t, C, G, W * kWarpSize>(","100","10"
"""


def test_sass_export_totals_ranks_and_opcodes(tmp_path):
    ex = ns.read_export(SASS.splitlines())
    assert ex is not None and len(ex.rows) == 5
    text = ns.summarize(ex, top=3)
    assert "total Warp Stall Sampling (All Samples): 2,000" in text
    assert "total Instructions Executed: 1,801" in text
    lines = text.splitlines()
    first = lines.index(next(x for x in lines if x.startswith("top 3")))
    # the largest row first, with its share and running share; only three rows listed
    assert lines[first + 1].split()[:3] == ["60.0%", "60.0%", "00007f00:"]
    assert lines[first + 2].split()[:3] == ["22.5%", "82.5%", "00007f20:"]
    assert lines[first + 3].split()[:3] == ["15.0%", "97.5%", "00007f10:"]
    assert not lines[first + 4].strip()
    ops = lines[lines.index("samples by opcode:") + 1:]
    # LDG 1,250 of 2,000 (two loads), HMMA 450, BAR 300 (the predicate skipped)
    assert ops[:3] == [" 62.5% LDG", " 22.5% HMMA", " 15.0% BAR"]


def test_cuda_export_sections_and_repeated_headers(tmp_path):
    ex = ns.read_export(CUDA.splitlines())
    assert ex is not None and len(ex.rows) == 3  # the repeated header is not a row
    assert ex.sections == ["File Path: /repo/csrc/cuda/tile.cuh"] * 2 + [
        "File Path: /repo/csrc/cuda/tiled_bwd.cuh"]
    text = ns.summarize(ex, top=5)
    assert "total Warp Stall Sampling (All Samples): 200" in text
    assert "50.0%  50.0% 275 [tiled_bwd.cuh]: 10" in text
    assert "samples by opcode" not in text  # source lines, not instructions


def test_export_without_sampling_column_exits_2(tmp_path, capsys):
    p = tmp_path / "x.csv"
    p.write_text('"# Address","Source"\n"0","EXIT"\n')
    assert ns.main([str(p)]) == 2
    assert "no 'warp stall sampling (all...' column" in capsys.readouterr().err
    q = tmp_path / "s.csv"
    q.write_text(SASS)
    assert ns.main([str(q), "--top", "2"]) == 0
    assert "== s.csv" in capsys.readouterr().out
