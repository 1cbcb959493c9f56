"""The attention kernels' launch configuration (csrc/cuda/layout.h) compiled for the host.

layout.h is plain C++ (no ATen, no CUDA headers), so the host C++ compiler builds it here, as
test_fastdiv.py does with fastdiv.h: its ``tiled_layout`` against a table of layouts
(tests/data/cuda_tiled_layouts.csv) recorded from the extension as it was before the layout
became a header of its own, when the overrides were environment variables (thousands of
sizes: T, H, C, n_theta, n_h, window, n_frames, forward and backward, with and without forced
strip widths, heads and warps per block and staging), and its checks of the overrides, the
warp kernels' lane choice and the 32-key rule. test_cuda_layout.py checks the same table
through the built library's ``cuda_tiled_layout`` op.

Each table row: the sizes, then the overrides (strip, heads, warps: 0 for none; pipelined: -1
for none), then the layout [cells per strip S, heads per block G, strips, warps per block W,
pipelined staging 1|0].
"""

from __future__ import annotations

import csv
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = Path(__file__).with_name("data") / "cuda_tiled_layouts.csv"
CXX = shutil.which("g++") or shutil.which("c++")
SIZES = ("T", "H", "C", "n_theta", "n_h", "window", "n_frames", "backward")
OVERRIDES = ("strip", "heads", "warps", "pipelined")
LAYOUT = ("out_strip", "out_heads", "out_n_strips", "out_warps", "out_pipelined")

HARNESS = r"""
#include <cstdint>
#include <cstdio>
#include "layout.h"
using namespace crossdepth_ops::cuda;
using namespace crossdepth_ops::cuda::tile;

int main(int argc, char** argv) {
  if (argc > 1) {  // the checks of the overrides and of the lane choice
    int bad = 0;
    const auto expect = [&](bool ok, const char* what) {
      if (!ok) { std::printf("failed: %s\n", what); ++bad; }
    };
    const TiledKernel F = TiledKernel::kForward, B = TiledKernel::kBackward;
    expect(layout_overrides_error(LayoutOverrides{}, F) == nullptr, "no override");
    expect(layout_overrides_error(LayoutOverrides{16, 4, 8, 1}, F) == nullptr, "valid fwd");
    expect(layout_overrides_error(LayoutOverrides{1, 1, 4, 0}, B) == nullptr, "valid bwd");
    expect(layout_overrides_error(LayoutOverrides{17, 0, 0, -1}, F) != nullptr, "strip 17");
    expect(layout_overrides_error(LayoutOverrides{-1, 0, 0, -1}, F) != nullptr, "strip -1");
    expect(layout_overrides_error(LayoutOverrides{0, 3, 0, -1}, F) != nullptr, "heads 3");
    expect(layout_overrides_error(LayoutOverrides{0, 0, 2, -1}, F) != nullptr, "warps 2");
    expect(layout_overrides_error(LayoutOverrides{0, 0, 8, -1}, B) != nullptr, "bwd warps 8");
    expect(layout_overrides_error(LayoutOverrides{0, 0, 0, 2}, F) != nullptr, "pipelined 2");
    // lanes: the smallest power of two L with L * E >= C; the wide E where it idles fewer
    expect(lanes_for(1, 8) == 1 && lanes_for(9, 8) == 2 && lanes_for(256, 8) == 32, "lanes");
    expect(lanes_for(257, 8) == 0, "too many channels");
    expect(wide_lanes(48, 8, 12) && !wide_lanes(64, 8, 12) && !wide_lanes(32, 8, 12), "wide");
    expect(wide_lanes(12, 4, 6) && !wide_lanes(16, 4, 6) && wide_lanes(384, 8, 12), "wide 2");
    expect(large_windows(400, 5, 200, 32) && !large_windows(255, 5, 200, 32), "32 keys");
    std::printf("bad %d\n", bad);
    return bad == 0 ? 0 : 1;
  }
  long long T, H, C, n_theta, n_h, window, n_frames, backward;
  int strip, heads, warps, pipelined;
  while (std::scanf("%lld %lld %lld %lld %lld %lld %lld %lld %d %d %d %d", &T, &H, &C, &n_theta,
                    &n_h, &window, &n_frames, &backward, &strip, &heads, &warps,
                    &pipelined) == 12) {
    const TiledLayout l = tiled_layout(
        T, H, C, n_theta, (window - 1) / 2, n_frames * n_h * n_theta,
        backward ? TiledKernel::kBackward : TiledKernel::kForward,
        LayoutOverrides{strip, heads, warps, pipelined});
    std::printf("%d %d %lld %d %d\n", l.strip, l.heads, static_cast<long long>(l.n_strips),
                l.warps, l.pipe ? 1 : 0);
  }
  return 0;
}
"""


def layout_table() -> list[dict[str, int]]:
    """The recorded layouts, one dict of SIZES, OVERRIDES and LAYOUT columns a row."""
    with TABLE.open(newline="") as f:
        return [{key: int(val) for key, val in row.items()} for row in csv.DictReader(f)]


def expected_layout(row: dict[str, int]) -> tuple[int, ...]:
    """The recorded layout of a table row: (S, G, strips, W, pipelined)."""
    return tuple(row[key] for key in LAYOUT)


@pytest.fixture(scope="module")
def layout_exe(tmp_path_factory) -> Path:
    """layout.h's harness, compiled by the host C++ compiler."""
    if CXX is None:
        pytest.skip("needs a host C++ compiler")
    tmp = tmp_path_factory.mktemp("layout")
    src = tmp / "layout_check.cpp"
    src.write_text(HARNESS)
    exe = tmp / "layout_check"
    subprocess.run([CXX, "-O1", "-std=c++17", "-Wall", "-Werror",
                    f"-I{ROOT / 'csrc' / 'cuda'}", str(src), "-o", str(exe)],
                   check=True, capture_output=True, text=True)
    return exe


def test_table_covers_the_size_families():
    """The recorded table spans both kernels, every head dim, strips of 1 to 16, every G and W
    and both stagings, with and without overrides."""
    rows = layout_table()
    assert len(rows) > 3000
    assert {r["backward"] for r in rows} == {0, 1}
    assert {r["C"] for r in rows} == {16, 32, 48, 64, 96, 128}
    assert {r["out_strip"] for r in rows} >= {1, 2, 3, 4, 8, 16}
    assert {r["out_heads"] for r in rows} == {1, 2, 4}
    assert {r["out_warps"] for r in rows} == {4, 8}
    assert {r["out_pipelined"] for r in rows} == {0, 1}
    forced = [r for r in rows if r["strip"] or r["heads"] or r["warps"] or r["pipelined"] >= 0]
    assert 1000 < len(forced) < len(rows)


def test_layout_header_reproduces_the_recorded_layouts(layout_exe):
    """layout.h's tiled_layout gives every recorded layout of the table, overrides included."""
    rows = layout_table()
    stdin = "".join(
        " ".join(str(r[key]) for key in (*SIZES, *OVERRIDES)) + "\n" for r in rows
    )
    res = subprocess.run([str(layout_exe)], input=stdin, capture_output=True, text=True,
                         check=True, timeout=120)
    got = [tuple(int(x) for x in line.split()) for line in res.stdout.splitlines()]
    assert len(got) == len(rows)
    wrong = [(r, g) for r, g in zip(rows, got, strict=True) if g != expected_layout(r)]
    assert not wrong, f"{len(wrong)} layouts differ, e.g. {wrong[:3]}"


def test_layout_header_checks_overrides_and_lanes(layout_exe):
    """Invalid overrides are named; the warp kernels' lane groups and the 32-key rule."""
    res = subprocess.run([str(layout_exe), "checks"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == "bad 0", res.stdout
