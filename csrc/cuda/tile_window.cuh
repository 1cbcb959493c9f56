// Window geometry of the tiled kernels: a block's strip of cells, the strip window's ranges of
// sorted positions (read by one warp, stored in shared memory), and the strip coordinates in
// which a key's membership in a row's window is one unsigned compare.
#pragma once

#include <cstdint>

#include "cuda/common.cuh"
#include "cuda/layout.h"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// A block's strip: `n` consecutive cells of one grid row (same frame and v), c0 the first.
// Strips of S cells tile every row from u = 0 (the last one shorter where S does not divide
// n_theta); S = 1 is one cell per block. All queries of a strip share one window: the rows
// v - r .. v + r, columns a .. a + len - 1 (mod n_theta) with a = u0 - r and len the cell
// window's columns plus n - 1; the host keeps len <= n_theta (tiled_layout), so the strip
// window never meets itself around the cylinder.
struct Strip {
  int64_t c0;
  int n;
};

__device__ __forceinline__ Strip strip_of(int64_t b, int S, const FastDiv& strips_per_row,
                                          const WindowGeom& g) {
  const int64_t row = div_nonneg(b, strips_per_row);
  const int64_t u0 = (b - row * strips_per_row.d) * S;
  const int64_t left = g.n_theta - u0;
  return Strip{row * g.n_theta + u0, static_cast<int>(left < S ? left : S)};
}

// The window rows of a strip (WindowRows of its first cell, widened by n - 1 columns).
__device__ __forceinline__ WindowRows strip_rows(const Strip& st, const WindowGeom& g) {
  WindowRows w = window_rows(st.c0, g);
  w.len += st.n - 1;
  return w;
}

// Columns per row of one cell's window (the window_rows len; 2r + 1 where n_theta > 2r).
__device__ __forceinline__ int cell_window_len(const WindowGeom& g) {
  const int64_t d_hi = g.r < g.n_theta - g.r - 1 ? g.r : g.n_theta - g.r - 1;
  return static_cast<int>(d_hi + g.r + 1);
}

// The window `w` as non-empty ranges of sorted positions, written by one warp: range i is
// [begin[i], begin[i] + start[i + 1] - start[i]), start[0] = 0, *n their count, in the order
// of for_each_row_range (rows ascending, part 0 before part 1). Two steps, so that a kernel
// can issue other loads between them: window_bounds (every lane of the warp: lane i reads row
// i's two parts, all rows in one round of loads; n_rows <= 32 since the window is <= 31,
// kMaxRanges) and store_window_ranges (a scan over the lanes puts each non-empty range in its
// place). One round of loads for all rows: a single thread walking them would issue n_rows
// dependent rounds while the block waits at its barrier.
struct LaneRanges {
  int64_t b[2];
  int64_t e[2];
};

__device__ __forceinline__ LaneRanges window_bounds(const WindowRows& w,
                                                    const int64_t* __restrict__ offsets,
                                                    int lane) {
  LaneRanges r{{0, 0}, {0, 0}};
  if (lane < w.n_rows) {
#pragma unroll
    for (int part = 0; part < 2; ++part) w.range(lane, part, offsets, &r.b[part], &r.e[part]);
  }
  return r;
}

// Every lane of the warp that called window_bounds (the callers read the key count,
// start[*n], from shared memory after their barrier).
__device__ __forceinline__ void store_window_ranges(const LaneRanges& r, int lane,
                                                    int64_t* begin, int64_t* start, int* n) {
  int64_t len[2];
#pragma unroll
  for (int part = 0; part < 2; ++part) {
    len[part] = r.e[part] > r.b[part] ? r.e[part] - r.b[part] : 0;
  }
  const int cnt = (len[0] > 0 ? 1 : 0) + (len[1] > 0 ? 1 : 0);
  int cnt_incl = cnt;              // inclusive scans over the lanes
  int64_t len_incl = len[0] + len[1];
#pragma unroll
  for (int d = 1; d < kWarpSize; d <<= 1) {
    const int c = __shfl_up_sync(0xffffffffu, cnt_incl, d);
    const int64_t l = __shfl_up_sync(0xffffffffu, len_incl, d);
    if (lane >= d) {
      cnt_incl += c;
      len_incl += l;
    }
  }
  int pos = cnt_incl - cnt;
  int64_t at = len_incl - len[0] - len[1];
#pragma unroll
  for (int part = 0; part < 2; ++part) {
    if (len[part] > 0) {
      begin[pos] = r.b[part];
      at += len[part];
      start[pos + 1] = at;
      ++pos;
    }
  }
  if (lane == 0) start[0] = 0;
  if (lane == kWarpSize - 1) *n = cnt_incl;
}

// A key of column x (strip coordinates: (u - a) mod n_theta) is in the window of a row of
// strip cell i exactly when 0 <= x - i < len1 (len1 = cell_window_len): one unsigned compare.
// Absent keys and rows carry columns that fail it for every partner (kNoKeyCol, kNoRowCol).
constexpr int kNoKeyCol = -(1 << 20);
constexpr int kNoRowCol = 1 << 29;
__device__ __forceinline__ bool in_strip_window(int key_col, int row_col, int len1) {
  return static_cast<unsigned>(key_col - row_col) < static_cast<unsigned>(len1);
}

// Column u (in [0, n_theta)) in strip coordinates: (u - a) mod n_theta, a the strip window's
// first column.
__device__ __forceinline__ int strip_column(int64_t u, int64_t a, int64_t n_theta) {
  const int64_t x = u - a;  // in (-n_theta, n_theta)
  return static_cast<int>(x < 0 ? x + n_theta : x);
}

// Sorted position of the idx-th key of the window (idx < start[n]).
__device__ __forceinline__ int64_t window_position(int64_t idx, const int64_t* begin,
                                                   const int64_t* start) {
  int j = 0;
  while (idx >= start[j + 1]) ++j;
  return begin[j] + (idx - start[j]);
}

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
