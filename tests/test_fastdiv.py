"""csrc/cuda/fastdiv.h (the tiled kernels' division by a launch-constant divisor: a
multiply-high and a shift) against C++'s `/`, compiled for the host: every n below 2^16 for the
divisors up to 300, and edge and random dividends for divisors up to 2^32 - 1 and beyond (the
64-bit fallback). The kernels compute their cells' columns and strips with it, so a wrong
quotient would stage the wrong keys; the CUDA tests check the kernels themselves on a GPU."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CXX = shutil.which("g++") or shutil.which("c++")

HARNESS = r"""
#include <cstdint>
#include <cstdio>
#include <vector>
#include "fastdiv.h"
using crossdepth_ops::cuda::FastDiv;
using crossdepth_ops::cuda::div_nonneg;
using crossdepth_ops::cuda::make_fastdiv;

static uint64_t state = 0x9e3779b97f4a7c15ull;
static uint64_t next() {  // splitmix64
  uint64_t z = (state += 0x9e3779b97f4a7c15ull);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}

int main() {
  long long checked = 0, wrong = 0;
  auto check = [&](int64_t n, const FastDiv& f) {
    ++checked;
    if (div_nonneg(n, f) != n / f.d) {
      if (++wrong <= 10) std::printf("wrong %lld / %lld\n", (long long)n, (long long)f.d);
    }
  };
  for (int64_t d = 1; d <= 300; ++d) {
    const FastDiv f = make_fastdiv(d);
    for (int64_t n = 0; n < 65536; ++n) check(n, f);
  }
  std::vector<int64_t> ds;
  for (int64_t d = 1; d <= 5000; ++d) ds.push_back(d);
  for (int k = 12; k <= 40; ++k) {
    for (int64_t e = -3; e <= 3; ++e) ds.push_back((int64_t{1} << k) + e);
  }
  for (int i = 0; i < 3000; ++i) ds.push_back(1 + static_cast<int64_t>(next() >> 32));
  for (int i = 0; i < 300; ++i) ds.push_back(1 + static_cast<int64_t>(next() >> 20));
  const int64_t max32 = (int64_t{1} << 32) - 1;
  for (const int64_t d : ds) {
    const FastDiv f = make_fastdiv(d);
    std::vector<int64_t> ns = {0, 1, 2, d - 1, d, d + 1, 2 * d - 1, 2 * d, max32, max32 - 1,
                               int64_t{1} << 31, (int64_t{1} << 31) - 1, int64_t{1} << 32,
                               (int64_t{1} << 40) + 7, INT64_MAX};
    for (int64_t q = 1; q <= 4; ++q) {
      const int64_t k = max32 / d - q + 1;  // the largest multiples below 2^32
      if (k > 0) { ns.push_back(k * d - 1); ns.push_back(k * d); ns.push_back(k * d + d - 1); }
    }
    for (int i = 0; i < 200; ++i) {
      ns.push_back(static_cast<int64_t>(next() >> 32));
      ns.push_back(static_cast<int64_t>(next() >> (1 + next() % 63)));
    }
    for (const int64_t n : ns) {
      if (n >= 0) check(n, f);
    }
  }
  std::printf("checked %lld wrong %lld\n", checked, wrong);
  return wrong == 0 ? 0 : 1;
}
"""


@pytest.mark.skipif(CXX is None, reason="needs a host C++ compiler")
def test_fastdiv_matches_division(tmp_path):
    src = tmp_path / "fastdiv_check.cpp"
    src.write_text(HARNESS)
    exe = tmp_path / "fastdiv_check"
    subprocess.run([CXX, "-O2", "-std=c++17", f"-I{ROOT / 'csrc' / 'cuda'}", str(src), "-o",
                    str(exe)], check=True, capture_output=True, text=True)
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout
    checked = int(r.stdout.split()[1])
    assert checked > 300 * 65536, r.stdout
