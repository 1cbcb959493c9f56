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


# ncu 2025's SASS export: the table, a "Kernel Name" row, then the same table again
SASS_TWICE = ('"Kernel Name","void k(int)"\n'
              '"Address","Source","Warp Stall Sampling (All Samples)","Instructions Executed",'
              '"stall_barrier","stall_long_sb"\n'
              '"0x7f00","LDG.E R4, desc[UR4][R2.64]","60","4","0","55"\n'
              '"0x7f10","BAR.SYNC.DEFER_BLOCKING 0x0","30","4","28","0"\n'
              '"0x7f20","@P0 IADD3 R1, R1, 0x1, RZ","10","4","0","0"\n')
SASS_TWICE += SASS_TWICE

# A source file of this repository with a seventh line to show: the listing names it under
# another root, as a build elsewhere would.
SOURCE = next(p for p in sorted((ROOT / "csrc").rglob("*.c*"))
              if len(p.read_text().splitlines()) >= 7 and p.read_text().splitlines()[6].strip())
SOURCE_REL = SOURCE.relative_to(ROOT / "csrc").as_posix()
LISTING = """\
.text._Z5otherv:
        /*0000*/                   EXIT ;
.text._Z1ki:
\t//## File "/elsewhere/csrc/cuda/tile.cuh", line 3
        /*0000*/                   LDG.E R4, desc[UR4][R2.64] ;
\t//## File "/elsewhere/csrc/cuda/tile.cuh", line 7
        /*0010*/                   BAR.SYNC.DEFER_BLOCKING 0x0 ;
\t//## File "/elsewhere/csrc/cuda/tile.cuh", line 3
        /*0020*/              @P0  IADD3 R1, R1, 0x1, RZ ;
""".replace("cuda/tile.cuh", SOURCE_REL)


def test_repeated_table_is_dropped_and_rows_show_their_stall_reasons():
    ex = ns.read_export(SASS_TWICE.splitlines())
    assert ex is not None and len(ex.rows) == 3 and ex.repeated == 3
    text = ns.summarize(ex, top=3)
    assert text.splitlines()[0] == "rows: 3 (3 repeated rows dropped)"
    assert "total Warp Stall Sampling (All Samples): 100" in text
    first = next(x for x in text.splitlines() if x.startswith(" 60.0%"))
    assert "[long_sb 55]" in first and "0x7f00: 4" in first


def test_listing_gives_the_samples_by_source_line(tmp_path, capsys):
    ex = ns.read_export(SASS_TWICE.splitlines())
    funcs = ns.read_listing(LISTING.splitlines())
    assert [f.name for f in funcs] == ["_Z5otherv", "_Z1ki"]
    assert funcs[1].offsets == [0, 0x10, 0x20]
    elsewhere = f"/elsewhere/csrc/{SOURCE_REL}"
    assert funcs[1].lines == [(elsewhere, 3), (elsewhere, 7), (elsewhere, 3)]
    found = ns.match_function(ex, funcs)
    assert found is not None and found[0].name == "_Z1ki" and found[1] == 1.0
    text = ns.summarize_lines(ex, found[0], top=5)
    rows = text.splitlines()[1:]
    # line 3 holds 70 of the 100 samples (two instructions), line 7 the barrier's 30; the
    # source text comes from this repository's csrc/ (the listing's path is elsewhere)
    assert rows[0].split()[:4] == ["70.0%", "70.0%", f"{SOURCE.name}:3", "8"]
    assert "[long_sb 55]" in rows[0]
    assert rows[1].split()[:4] == ["30.0%", "100.0%", f"{SOURCE.name}:7", "4"]
    here = SOURCE.read_text().splitlines()
    assert here[6].strip() and rows[1].endswith(here[6].strip()[:90])
    # through main: the listing file; one whose functions do not match exits 3
    csv_path, lst = tmp_path / "k.csv", tmp_path / "k.sass"
    csv_path.write_text(SASS_TWICE)
    lst.write_text(LISTING)
    assert ns.main([str(csv_path), "--listing", str(lst)]) == 0
    assert "100.0% of the opcodes equal" in capsys.readouterr().out
    lst.write_text(LISTING.replace("BAR.SYNC", "NOP"))
    assert ns.main([str(csv_path), "--listing", str(lst), "--top", "2"]) == 3
    assert "no function of 2 in the listing" in capsys.readouterr().out
