// Device and host helpers of the tiled tensor-core kernels (windowed_attention_fwd_tiled.cu,
// windowed_attention_bwd_tiled.cu): tile sizes, bf16/f16 packing, mma.sync m16n8k16, the
// window's ranges of sorted positions in shared memory, and 16-byte aligned inputs.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <tuple>
#include <type_traits>

#include "cuda/common.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// Warps per block W of the tiled kernels: 8 for the forward where its strips hold several
// cells (else 4), 4 for the backward passes, either on request (tiled_layout). The kernels
// take W, the block-wide helpers below its thread count, as a template argument; kTileWarps
// is the reference W of the register budget.
constexpr int kTileWarps = 4;
// Blocks per SM the tiled forward's registers are budgeted for: 4 (up to 128 registers) for
// C <= 48, 3 (up to 170) for C <= 96, 2 above. At C = 48, 128 registers spill 8-12 bytes in
// the key loop, but a budget of 3 blocks (156-160 registers, no spill) ran the 1M forward
// 1.2x slower (H100, run 3): the kernel is latency-bound and the fourth block hides more.
// With W = 8 warps per block, half the blocks (at least 1) for the same warps per SM.
constexpr int tile_min_blocks(int C, int W) {
  const int blocks = (C > 96 ? 2 : (C > 48 ? 3 : 4)) * kTileWarps / W;
  return blocks > 0 ? blocks : 1;
}
constexpr int kRowsPerWarp = 16;
constexpr int kKeyChunk = 64;
constexpr int kMaxRanges = 64;  // 2 per window row: window <= 31

// Two floats packed into one 32-bit register of the input's 16-bit type (lo in the low half).
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::BFloat16*) {
  const __nv_bfloat162 p = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::Half*) {
  const __half2 p = __floats2half2_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}

// x.lo * y.lo + x.hi * y.hi in float, for two registers of two 16-bit values each (pack2's
// layout).
__device__ __forceinline__ float dot2(uint32_t x, uint32_t y, c10::BFloat16*) {
  const float2 a = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&x));
  const float2 b = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&y));
  return fmaf(a.y, b.y, a.x * b.x);
}
__device__ __forceinline__ float dot2(uint32_t x, uint32_t y, c10::Half*) {
  const float2 a = __half22float2(*reinterpret_cast<const __half2*>(&x));
  const float2 b = __half22float2(*reinterpret_cast<const __half2*>(&y));
  return fmaf(a.y, b.y, a.x * b.x);
}

// Four 8x8 matrices of 16-bit elements from shared memory, one instruction (ldmatrix, sm_75+):
// lanes 8j .. 8j + 7 give the 16-byte-aligned row addresses of matrix j, and r[j] receives
// matrix j's elements (row gid, columns 2 tig, 2 tig + 1), or with Trans (row 2 tig and
// 2 tig + 1, column gid), lo in the low half: the fragments of mma_16816's A and B operands.
template <bool Trans>
__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const void* row) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 750
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(row));
  if constexpr (Trans) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
  } else {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
  }
#else
  __trap();
#endif
}

// 16 bytes from global to shared memory without passing through registers (cp.async, sm_80+):
// where `ok` is false nothing is read and the 16 bytes are zero-filled (`src` must still be a
// valid address). The copies of one thread form groups (cp_async_commit); cp_async_wait<N>
// returns once at most N of its groups are in flight; a barrier after it makes the data
// visible to the block.
__device__ __forceinline__ void cp_async_16(void* dst, const void* src, bool ok) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n"
               :
               : "r"(addr), "l"(src), "r"(ok ? 16 : 0));
#else
  __trap();
#endif
}
__device__ __forceinline__ void cp_async_commit() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.commit_group;\n" ::);
#endif
}
template <int N>
__device__ __forceinline__ void cp_async_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N));
#endif
}

// d += a * b on tensor cores: A 16x16 (row), B 16x8 (col), D 16x8 float32; TYPE is the PTX
// type of A and B (bf16 or f16).
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
#define CROSSDEPTH_MMA_16816(TYPE)                                                            \
  asm volatile("mma.sync.aligned.m16n8k16.row.col.f32." TYPE "." TYPE                         \
               ".f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"                 \
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])                                \
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]))
#else
#define CROSSDEPTH_MMA_16816(TYPE) __trap()
#endif
__device__ __forceinline__ void mma_16816(float (&d)[4], const uint32_t (&a)[4],
                                          const uint32_t (&b)[2], c10::BFloat16*) {
  CROSSDEPTH_MMA_16816("bf16");
}
__device__ __forceinline__ void mma_16816(float (&d)[4], const uint32_t (&a)[4],
                                          const uint32_t (&b)[2], c10::Half*) {
  CROSSDEPTH_MMA_16816("f16");
}
#undef CROSSDEPTH_MMA_16816

// Fragment layout of mma.m16n8k16 (PTX ISA, "Matrix Fragments for mma.m16n8k16"), with
// gid = lane / 4 and tig = lane % 4:
//   A (16 x 16): a[0] = (gid, 2tig..2tig+1), a[1] = (gid+8, 2tig..), a[2] = (gid, 8+2tig..),
//                a[3] = (gid+8, 8+2tig..);
//   B (16 x 8):  b[0] = (2tig..2tig+1, gid), b[1] = (8+2tig..8+2tig+1, gid);
//   D (16 x 8):  d[0..1] = (gid, 2tig..2tig+1), d[2..3] = (gid+8, 2tig..2tig+1).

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
// place). Before change 19 thread 0 walked the rows one after another: n_rows dependent rounds
// of loads (sm_90 SASS: one loop iteration a row) while the block waited at its barrier.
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

// --------------------------------------------------------------------- block building blocks

// Shared-memory row stride (elements) of a staged (kKeyChunk, C) tile: conflict-free fragments.
constexpr int64_t row_stride(int64_t C) { return C + 8; }
template <int C>
constexpr int kLd = static_cast<int>(row_stride(C));

// Shared-memory stride (elements) between the staged tiles of consecutive heads: kKeyChunk
// rows, padded by C mod 64 elements so that a key's G head rows, adjacent in global memory,
// also follow each other in the banks (head stride = 2 C bytes mod 128). Unpadded (7,168 bytes
// at C = 48, 0 mod 128) the eight 16-byte stores of a phase that crosses from one head to the
// next hit the same banks twice. The padding is a multiple of 16 bytes (C is), so every tile
// stays 16-byte aligned; the fragment reads (row stride kLd) are unchanged.
constexpr int64_t head_stride(int64_t C) { return kKeyChunk * row_stride(C) + C % 64; }
template <int C>
constexpr int kHeadStride = static_cast<int>(head_stride(C));

// The block past the last strip (blockIdx.x == n_strips) zeroes, for head h, the rows
// (s * H + h) * C of a (and of b when not null) of the tokens sorted past offsets[n_cells],
// and sets f[s * H + h] = f_value when f is not null (the forward's lse = -inf, the dQ pass's
// D = 0).
template <typename scalar_t, int C, int kThreads>
__device__ __forceinline__ void zero_off_grid(const int64_t* __restrict__ offsets,
                                              const int64_t* __restrict__ order, int64_t n_cells,
                                              int64_t T, int64_t H, int64_t h, scalar_t* a,
                                              scalar_t* b, float* f, float f_value) {
  for (int64_t p = offsets[n_cells] + threadIdx.x; p < T; p += kThreads) {
    const int64_t s = order[p];
    const int64_t row = (s * H + h) * C;
#pragma unroll
    for (int i = 0; i < C; ++i) {
      a[row + i] = static_cast<scalar_t>(0.0f);
      if (b != nullptr) b[row + i] = static_cast<scalar_t>(0.0f);
    }
    if (f != nullptr) f[s * H + h] = f_value;
  }
}

// This thread's two rows (gid and gid + 8) of the warp's 16 tokens at sorted positions
// w0 .. w0 + 15 (rows at or past `end`, or of an inactive warp, are not ok): token, camera and
// strip cell index col = cell - c0 (kNoRowCol where not ok).
struct RowTokens {
  int64_t tok[2];
  int64_t img[2];
  int col[2];
  bool ok[2];
};

__device__ __forceinline__ RowTokens row_tokens(int64_t w0, int64_t end, bool active, int gid,
                                                const int64_t* __restrict__ order,
                                                const int64_t* __restrict__ image_id,
                                                const int64_t* __restrict__ cell, int64_t c0) {
  RowTokens rt;
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    const int64_t p = w0 + gid + 8 * r;
    rt.ok[r] = active && p < end;
    rt.tok[r] = rt.ok[r] ? order[p] : 0;
    rt.img[r] = rt.ok[r] ? image_id[rt.tok[r]] : std::numeric_limits<int64_t>::min();
    rt.col[r] = rt.ok[r] ? static_cast<int>(cell[rt.tok[r]] - c0) : kNoRowCol;
  }
  return rt;
}

// rt's tokens read again from `order` (after the key loop: two loads per thread cost less
// than holding four registers across the loop, where the C = 48 forward spills).
__device__ __forceinline__ void reload_row_tokens(RowTokens& rt, int64_t w0, int gid,
                                                  const int64_t* __restrict__ order) {
#pragma unroll
  for (int r = 0; r < 2; ++r) rt.tok[r] = rt.ok[r] ? order[w0 + gid + 8 * r] : 0;
}

// The candidate bits of this thread's 32 score entries of a chunk (bit nt * 4 + e: D entry e
// of n-tile nt, row gid + 8 (e >> 1), key nt * 8 + 2 tig + (e & 1)): in the row's strip window
// and (with exclude_same_image) of another camera. Zero on every lane of a warp means the
// chunk adds nothing to the warp's rows, and the warp skips it (bit-identically: its
// softmax and gradient terms would all be exact zeros). sCol and sImg must be 16-byte aligned
// (kChunkAlign): a thread's two keys of an n-tile are adjacent, so it reads their columns as
// one 8-byte word and their cameras as one 16-byte word (8 + 8 shared loads a chunk), and the
// tests are evaluated without short-circuit, so no load is predicated per entry. Before
// (change 24), each entry loaded its key's camera under its own predicate and set its bit
// with a clear and a conditional set: about 450 instructions a warp and chunk where these
// take about 200 (sm_90, the 4x dK/dV pass), and on an H100 at 4x the ncu samples of the mask
// were 17-20% of each backward pass's; with it the 4x forward took 0.662 against 0.756-0.762
// ms and the backward 1.652-1.655 against 1.892-1.895 (benchmarks/results/
// device_nvidia-h100_2026-12-23_1936_ab-chunk_mask_vec). Same bits, so bit-identical.
constexpr int kChunkAlign = 16;
__device__ __forceinline__ uint32_t chunk_mask(const RowTokens& rt, const int* sCol,
                                               const int64_t* sImg, int len1,
                                               bool exclude_same_image, int tig) {
  uint32_t bits = 0u;
#pragma unroll
  for (int nt = 0; nt < kKeyChunk / 8; ++nt) {
    const int key = nt * 8 + 2 * tig;
    const int2 kc = *reinterpret_cast<const int2*>(sCol + key);
    longlong2 ki = make_longlong2(0, 0);
    if (exclude_same_image) ki = *reinterpret_cast<const longlong2*>(sImg + key);
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const int r = e >> 1;
      const int col = (e & 1) ? kc.y : kc.x;
      const int64_t img = (e & 1) ? ki.y : ki.x;
      const bool in_window = in_strip_window(col, rt.col[r], len1);
      const bool other = !exclude_same_image || img != rt.img[r];
      if (in_window & other) bits |= 1u << (nt * 4 + e);
    }
  }
  return bits;
}

// A block's work units with G heads per block: (16-row tile, head) pairs of the cell's rows
// [qb, qe), head fastest, one per warp per pass (W per pass).
__device__ __forceinline__ int64_t tile_units(int64_t qb, int64_t qe, int n_heads) {
  return ((qe - qb + kRowsPerWarp - 1) / kRowsPerWarp) * n_heads;
}

// Unit u0 + warp of a pass: whether the warp has one (warp-uniform), its head's index in the
// block (hh, 0 when inactive) and its first row's sorted position w0.
struct TileUnit {
  bool active;
  int hh;
  int64_t w0;
};

__device__ __forceinline__ TileUnit tile_unit(int64_t u0, int warp, int64_t n_units,
                                              int n_heads, int64_t qb) {
  const int64_t unit = u0 + warp;
  TileUnit t;
  t.active = unit < n_units;
  t.hh = t.active ? static_cast<int>(unit % n_heads) : 0;
  t.w0 = qb + (t.active ? unit / n_heads : 0) * kRowsPerWarp;
  return t;
}

// A fragments of the rows x[(tok * H + h) * C + :] (zeros for rows that are not ok).
template <typename scalar_t, int C>
__device__ __forceinline__ void load_a(const scalar_t* __restrict__ x, const RowTokens& rt,
                                       int64_t H, int64_t h, int tig,
                                       uint32_t (&a)[C / 16][4]) {
#pragma unroll
  for (int ks = 0; ks < C / 16; ++ks) {
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int r = j & 1;
      const int64_t off = (rt.tok[r] * H + h) * C + ks * 16 + (j >> 1) * 8 + 2 * tig;
      a[ks][j] = rt.ok[r] ? *reinterpret_cast<const uint32_t*>(x + off) : 0u;
    }
  }
}

// Thread tid < kKeyChunk: the image of the token of window position k0 + tid (INT64_MIN for
// none) into sImg[tid] and its column in strip coordinates, (u - a) mod n_theta, into sCol[tid]
// (kNoKeyCol for none); returns the token (-1 past n_keys).
__device__ __forceinline__ int64_t stage_chunk_token(int tid, int64_t k0, int64_t n_keys,
                                                     const int64_t* __restrict__ order,
                                                     const int64_t* __restrict__ image_id,
                                                     const int64_t* __restrict__ cell,
                                                     const int64_t* begin, const int64_t* start,
                                                     int64_t a, const FastDiv& theta,
                                                     int64_t* sImg, int* sCol) {
  const int64_t idx = k0 + tid;
  const int64_t s = idx < n_keys ? order[window_position(idx, begin, start)] : -1;
  if (s >= 0) {
    const int col = strip_column(cell_column(cell[s], theta), a, theta.d);
    sImg[tid] = image_id[s];
    sCol[tid] = col;
  } else {
    sImg[tid] = std::numeric_limits<int64_t>::min();
    sCol[tid] = kNoKeyCol;
  }
  return s;
}

// ------------------------------------------------------------------------- sorted space
// Optionally (tiled_sorted), the chunk side of a tiled kernel (K and V; Q and dO in the
// dK/dV pass) and the tokens' camera, column and, for the dK/dV pass, lse and D are gathered
// into bucket order once per call (sorted_gather below). A chunk's rows then load from their
// sorted positions p (contiguous runs along the window's ranges) instead of through
// order[p]: tokens and rows stage in parallel, one dependent load and one barrier fewer per
// chunk. Costs two (T, H, C) temporaries per launch.
struct SortedSide {
  const int64_t* img;   // (T,) image_id[order[p]]; null: token mode (nothing gathered)
  const int* col;       // (T,) u = cell mod n_theta of order[p] (0 for invalid tokens)
  const float* lse;     // (T, H) lse[order[p]] (the dK/dV pass), else null
  const float* delta;   // (T, H) D[order[p]] (the dK/dV pass), else null
};

// Thread tid < kKeyChunk, sorted space: the camera and strip column of window key k0 + tid as
// stage_chunk_token; returns its sorted position (-1 past n_keys).
__device__ __forceinline__ int64_t stage_chunk_token_sorted(int tid, int64_t k0, int64_t n_keys,
                                                            const SortedSide& sd,
                                                            const int64_t* begin,
                                                            const int64_t* start, int64_t a,
                                                            int64_t n_theta, int64_t* sImg,
                                                            int* sCol) {
  const int64_t idx = k0 + tid;
  const int64_t p = idx < n_keys ? window_position(idx, begin, start) : -1;
  if (p >= 0) {
    const int col = strip_column(sd.col[p], a, n_theta);
    sImg[tid] = sd.img[p];
    sCol[tid] = col;
  } else {
    sImg[tid] = std::numeric_limits<int64_t>::min();
    sCol[tid] = kNoKeyCol;
  }
  return p;
}

// stage_chunk_token_sorted in sorted space (sd.img set), else stage_chunk_token: the plain
// staging's token stager for both spaces; returns the token (token space) or the position.
__device__ __forceinline__ int64_t stage_chunk_token_any(
    int tid, int64_t k0, int64_t n_keys, const SortedSide& sd, const int64_t* __restrict__ order,
    const int64_t* __restrict__ image_id, const int64_t* __restrict__ cell, const int64_t* begin,
    const int64_t* start, int64_t a, const FastDiv& theta, int64_t* sImg, int* sCol) {
  return sd.img != nullptr
             ? stage_chunk_token_sorted(tid, k0, n_keys, sd, begin, start, a, theta.d, sImg,
                                        sCol)
             : stage_chunk_token(tid, k0, n_keys, order, image_id, cell, begin, start, a,
                                 theta, sImg, sCol);
}

// The element offset (s * H + h0) * C of head h0 of row s (a token, or in sorted space a sorted
// position) of a (T, H, C) tensor, or -1 for no row (s < 0, past the window): what the
// pipelined token stagers put in sRow and the row stager adds a vector's place to.
template <int C>
__device__ __forceinline__ int64_t row_offset(int64_t s, int64_t H, int64_t h0) {
  return s >= 0 ? (s * H + h0) * C : -1;
}

// The 16-byte vector at element offset `base` of y1 and of y2 (head h0 + hh of a row, vector
// vec) into key `key`'s place in the staged tiles sY1, sY2 (head-major, stage_chunk_rows'
// layout), through cp.async; zeros where not ok (nothing read; base is not used). The copy of
// both row stagers.
template <typename scalar_t, int C>
__device__ __forceinline__ void cp_async_row_vector(const scalar_t* __restrict__ y1,
                                                    const scalar_t* __restrict__ y2,
                                                    int64_t base, int hh, int vec, int key,
                                                    bool ok, scalar_t* sY1, scalar_t* sY2) {
  if (!ok) base = 0;
  const int dst = hh * kHeadStride<C> + key * kLd<C> + vec * 8;
  cp_async_16(sY1 + dst, y1 + base, ok);
  cp_async_16(sY2 + dst, y2 + base, ok);
}

// The whole block, the plain (unpipelined) staging: the rows of window keys k0 .. k0 + 63
// into sY1 and sY2 as stage_chunk_rows lays them out, without a staged token: each thread
// finds its key's sorted position p itself (one window_position a thread), reads the key's
// token order[p] (in sorted space, sd.img set: ys1, ys2 are gathered, row p) and issues
// its 16-byte vectors through cp.async (zeros past the window); the caller commits the group
// and waits before its barrier. So the rows need no barrier after the chunk's tokens are
// staged, and their loads wait on one dependent load (order) instead of the token stager's
// two (order, then cell and camera) and a barrier. Key of a thread: lane % KPW of its warp's
// KPW = 64 / W keys; its TPK = 32 / KPW lanes of that key take vectors sub, sub + TPK, ...
// (sub = lane / KPW), so a phase of 8 lanes stores 8 keys' vector (row stride kLd<C>:
// distinct banks) and the TPK lanes of a key read TPK adjacent vectors of its row.
template <typename scalar_t, int C, int G, int kThreads>
__device__ __forceinline__ void stage_chunk_rows_direct(int64_t k0, int64_t n_keys,
                                                        const int64_t* begin,
                                                        const int64_t* start,
                                                        const SortedSide& sd,
                                                        const int64_t* __restrict__ order,
                                                        const scalar_t* __restrict__ y1,
                                                        const scalar_t* __restrict__ y2,
                                                        int64_t H, int64_t h0, int n_heads,
                                                        scalar_t* sY1, scalar_t* sY2) {
  static_assert(kThreads % kWarpSize == 0 && kKeyChunk % (kThreads / kWarpSize) == 0 &&
                    kKeyChunk * kWarpSize % kThreads == 0,
                "a whole number of keys per warp and of lanes per key");
  constexpr int VPR = C / 8;     // 16-byte vectors per row
  constexpr int VPK = G * VPR;   // per key
  constexpr int KPW = kKeyChunk * kWarpSize / kThreads;  // keys per warp
  constexpr int TPK = kWarpSize / KPW;                    // lanes per key
  const int lane = threadIdx.x % kWarpSize;
  const int key = threadIdx.x / kWarpSize * KPW + lane % KPW;
  const int sub = lane / KPW;
  const int64_t idx = k0 + key;
  const bool in_window = idx < n_keys;
  int64_t s = 0;
  if (in_window) {
    const int64_t p = window_position(idx, begin, start);
    s = sd.img != nullptr ? p : order[p];
  }
#pragma unroll
  for (int j = 0; j < (VPK + TPK - 1) / TPK; ++j) {
    const int i = sub + j * TPK;  // this lane's j-th vector of the key's VPK
    if (i >= VPK) break;
    const int hh = i / VPR;
    const int vec = i % VPR;
    cp_async_row_vector<scalar_t, C>(y1, y2, (s * H + h0 + hh) * C + vec * 8, hh, vec, key,
                                     in_window && hh < n_heads, sY1, sY2);
  }
}

// The whole block: for heads h0 .. h0 + n_heads - 1 (n_heads <= G), the rows of y1 and y2 of
// the chunk's keys into sY1 and sY2, head-major (G tiles kHeadStride<C> apart, each
// [kKeyChunk][kLd<C>]), as 16-byte vectors; zeros past the window. sRow[key] is the key's
// row_offset (head h0), staged with its token, or -1 past the window: each of a thread's
// vectors adds its place to it (one 64-bit add; computing (s * H + h0 + hh) * C for every
// vector took 10-11% of the 4x backward passes' ncu samples, 2026-12-23). One key's heads
// are adjacent in memory, so a key's G * C elements load as one contiguous run. Through
// cp.async, issued without waiting (the pipelined staging): the caller commits the group and
// waits before its barrier.
template <typename scalar_t, int C, int G, int kThreads>
__device__ __forceinline__ void stage_chunk_rows(const int64_t* sRow,
                                                 const scalar_t* __restrict__ y1,
                                                 const scalar_t* __restrict__ y2, int n_heads,
                                                 scalar_t* sY1, scalar_t* sY2) {
  constexpr int VPR = C / 8;  // 16-byte vectors per row
  constexpr int VPK = G * VPR;  // per key
  for (int i = threadIdx.x; i < kKeyChunk * VPK; i += kThreads) {
    const int key = i / VPK;
    const int hh = (i % VPK) / VPR;
    const int vec = i % VPR;
    const int64_t row0 = sRow[key];
    cp_async_row_vector<scalar_t, C>(y1, y2, row0 + (hh * C + vec * 8), hh, vec, key,
                                     row0 >= 0 && hh < n_heads, sY1, sY2);
  }
}

// The plain (unpipelined) chunk loop of the tiled kernels, for the whole block: for each chunk
// of window keys k0 = 0, 64, ... < n_keys, after a barrier (the previous chunk consumed),
// rows(k0) issues the chunk's rows through cp.async (stage_chunk_rows_direct: no staged token
// needed), tokens(k0) stages its tokens while they are in flight (the caller picks the threads
// tid < kKeyChunk), then one wait and one barrier cover both and consume() runs the products
// on buffer 0: two barriers per chunk.
template <typename Rows, typename Tokens, typename Consume>
__device__ __forceinline__ void for_each_chunk_plain(int64_t n_keys, Rows&& rows,
                                                     Tokens&& tokens, Consume&& consume) {
  for (int64_t k0 = 0; k0 < n_keys; k0 += kKeyChunk) {
    __syncthreads();
    rows(k0);
    cp_async_commit();
    tokens(k0);
    cp_async_wait<0>();
    __syncthreads();
    consume();
  }
}

// The pipelined chunk loop of the tiled kernels (tiled_pipelined), for the whole block, which
// owns the buffer rotation (token buffer nb = c % 3, row buffer buf = c & 1) and calls, for
// chunks c < n_chunks only: tokens(c, nb) to stage chunk c's tokens (the caller picks the
// threads tid < kKeyChunk), rows(nb, buf) to issue and commit, through cp.async, the rows of
// the tokens in token buffer nb into row buffer buf, consume(nb, buf) to run chunk c's
// products. Chunk c + 1's rows are in flight while c is consumed, c + 2's tokens are staged
// after it: two barriers per chunk. The first barrier also waits for whatever the block
// consumed before (the previous pass's chunks).
template <typename Tokens, typename Rows, typename Consume>
__device__ __forceinline__ void for_each_chunk_pipelined(int64_t n_chunks, Tokens&& tokens,
                                                         Rows&& rows, Consume&& consume) {
  const auto token_buf = [](int64_t c) { return static_cast<int>(c % 3); };
  const auto row_buf = [](int64_t c) { return static_cast<int>(c & 1); };
  const auto stage_tokens = [&](int64_t c) {
    if (c < n_chunks) tokens(c, token_buf(c));
  };
  __syncthreads();
  stage_tokens(0);
  stage_tokens(1);
  __syncthreads();
  if (n_chunks > 0) rows(token_buf(0), row_buf(0));
  for (int64_t c = 0; c < n_chunks; ++c) {
    if (c > 0) __syncthreads();  // chunk c - 1 consumed, tokens of c + 1 staged
    if (c + 1 < n_chunks) {
      rows(token_buf(c + 1), row_buf(c + 1));
      cp_async_wait<1>();  // this thread's copies of chunk c have landed
    } else {
      cp_async_wait<0>();
    }
    __syncthreads();  // everyone's copies of chunk c are visible
    consume(token_buf(c), row_buf(c));
    stage_tokens(c + 2);
  }
}

// d[nt] = A sY^T: the 16 rows' products with NK staged rows from sY (the chunk's 64, or a
// part of them: NK / 8 n-tiles of 8). B of n-tile nt, k-step ks is rows nt * 8 .. + 7,
// channels ks * 16 .. + 15 of sY as stored: one ldmatrix_x4 per (n-tile pair, k-step) gives
// both n-tiles' fragments (matrix j: n-tile nt + j / 2, channels + 8 (j & 1)); the kLd<C>
// stride keeps its eight rows conflict-free.
template <typename scalar_t, int C, int NK = kKeyChunk>
__device__ __forceinline__ void mma_rows_t(const uint32_t (&a)[C / 16][4],
                                           const scalar_t* sY, int gid, int tig,
                                           float (&d)[NK / 8][4]) {
  static_assert(NK % 16 == 0 && NK <= kKeyChunk, "n-tiles in pairs, within a chunk");
  const int lane = gid * 4 + tig;
  const int j = lane >> 3;
  // this lane's row address: row (j >> 1) * 8 + (lane & 7) of the n-tile pair, half j & 1
  const scalar_t* const row = sY + ((j >> 1) * 8 + (lane & 7)) * kLd<C> + (j & 1) * 8;
#pragma unroll
  for (int nt = 0; nt < NK / 8; nt += 2) {
#pragma unroll
    for (int e = 0; e < 4; ++e) d[nt][e] = d[nt + 1][e] = 0.0f;
#pragma unroll
    for (int ks = 0; ks < C / 16; ++ks) {
      uint32_t r[4];
      ldmatrix_x4<false>(r, row + nt * 8 * kLd<C> + ks * 16);
      const uint32_t b0[2] = {r[0], r[1]}, b1[2] = {r[2], r[3]};
      mma_16816(d[nt], a[ks], b0, static_cast<scalar_t*>(nullptr));
      mma_16816(d[nt + 1], a[ks], b1, static_cast<scalar_t*>(nullptr));
    }
  }
}

// acc += P sY: P the score tiles of NK staged rows (D layout, rounded to scalar_t: tiles 2kk,
// 2kk + 1 are the A fragment of rows 16kk .. 16kk + 15), sY those staged (NK, C) rows (the
// chunk's 64, or a part of them). B of k-step kk, n-tile nt is sY's rows 16kk .. + 15,
// channels nt * 8 .. + 7, transposed: one transposing ldmatrix_x4 per (k-step, n-tile pair)
// (matrix j: rows + 8 (j & 1), n-tile nt + j / 2). The k-steps run in row order, so the
// parts of a chunk taken in order add to acc what the whole chunk would, bit for bit.
template <typename scalar_t, int C, int NK = kKeyChunk>
__device__ __forceinline__ void mma_p_rows(const float (&p)[NK / 8][4],
                                           const scalar_t* sY, int gid, int tig,
                                           float (&acc)[C / 8][4]) {
  static_assert(C % 16 == 0, "n-tiles in pairs");
  static_assert(NK % 16 == 0 && NK <= kKeyChunk, "k-steps of 16 rows, within a chunk");
  constexpr int LD = kLd<C>;
  scalar_t* const tag = nullptr;  // selects the pack2 / mma_16816 overload
  const int lane = gid * 4 + tig;
  const int j = lane >> 3;
  // this lane's row address: key row (j & 1) * 8 + (lane & 7) of the k-step, n-tile j >> 1
  const scalar_t* const row = sY + ((j & 1) * 8 + (lane & 7)) * LD + (j >> 1) * 8;
#pragma unroll
  for (int kk = 0; kk < NK / 16; ++kk) {
    const uint32_t pa[4] = {pack2(p[2 * kk][0], p[2 * kk][1], tag),
                            pack2(p[2 * kk][2], p[2 * kk][3], tag),
                            pack2(p[2 * kk + 1][0], p[2 * kk + 1][1], tag),
                            pack2(p[2 * kk + 1][2], p[2 * kk + 1][3], tag)};
#pragma unroll
    for (int nt = 0; nt < C / 8; nt += 2) {
      uint32_t r[4];
      ldmatrix_x4<true>(r, row + kk * 16 * LD + nt * 8);
      const uint32_t b0[2] = {r[0], r[1]}, b1[2] = {r[2], r[3]};
      mma_16816(acc[nt], pa, b0, tag);
      mma_16816(acc[nt + 1], pa, b1, tag);
    }
  }
}

// dst[(tok * H + h) * C + :] = acc * factor[r] for this thread's ok rows r.
template <typename scalar_t, int C>
__device__ __forceinline__ void store_rows(scalar_t* __restrict__ dst, const RowTokens& rt,
                                           int64_t H, int64_t h, int tig,
                                           const float (&acc)[C / 8][4],
                                           const float (&factor)[2]) {
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    if (!rt.ok[r]) continue;
    scalar_t* row = dst + (rt.tok[r] * H + h) * C;
#pragma unroll
    for (int nt = 0; nt < C / 8; ++nt) {
      *reinterpret_cast<uint32_t*>(row + nt * 8 + 2 * tig) =
          pack2(acc[nt][2 * r] * factor[r], acc[nt][2 * r + 1] * factor[r],
                static_cast<scalar_t*>(nullptr));
    }
  }
}

// ----------------------------------------------------------------------------- host helpers

template <typename T>
struct TypeTag {
  using type = T;
};

// Calls fn(TypeTag<c10::Half>) or fn(TypeTag<c10::BFloat16>) for q's dtype (checked before).
template <typename Fn>
void dispatch_half_types(at::ScalarType dtype, Fn&& fn) {
  if (dtype == at::kHalf) {
    fn(TypeTag<c10::Half>{});
  } else {
    fn(TypeTag<c10::BFloat16>{});
  }
}

// Calls fn(std::integral_constant<int, C>) for the head dims the tiled kernels are built for,
// 16, 32, 48, 64 and, when MaxC >= 128, 96 and 128.
template <int MaxC, typename Fn>
void dispatch_tile_dim(int64_t C, Fn&& fn) {
  switch (C) {
    case 16: return fn(std::integral_constant<int, 16>{});
    case 32: return fn(std::integral_constant<int, 32>{});
    case 48: return fn(std::integral_constant<int, 48>{});
    case 64: return fn(std::integral_constant<int, 64>{});
    default: break;
  }
  if constexpr (MaxC >= 128) {
    if (C == 96) return fn(std::integral_constant<int, 96>{});
    if (C == 128) return fn(std::integral_constant<int, 128>{});
  }
  TORCH_CHECK(false, "tiled attention kernel: unsupported head dim ", C);
}

// An empty kernel: its attributes tell which code the driver loaded for the current device.
// A build without sm_80+ code (e.g. TORCH_CUDA_ARCH_LIST="7.5+PTX") JIT-compiles compute_75
// PTX on an sm_80 card, where mma_16816 is __trap(): the tiled kernels must not run then.
namespace {
__global__ void tiled_arch_probe() {}
}  // namespace

// Whether the code loaded for `device` was compiled for compute capability >= 8.0 (cached).
inline bool mma_code_loaded(int device) {
  constexpr int kMaxDevices = 64;
  static std::atomic<int> cached[kMaxDevices] = {};  // 0 unknown, 1 yes, 2 no
  if (device < 0 || device >= kMaxDevices) return false;
  int state = cached[device].load(std::memory_order_relaxed);
  if (state == 0) {
    const c10::cuda::CUDAGuard guard(static_cast<c10::DeviceIndex>(device));
    cudaFuncAttributes attr{};
    const bool ok = cudaFuncGetAttributes(&attr, tiled_arch_probe) == cudaSuccess &&
                    attr.ptxVersion >= 80;
    (void)cudaGetLastError();  // a failed query must not leave a sticky error behind
    state = ok ? 1 : 2;
    cached[device].store(state, std::memory_order_relaxed);
  }
  return state == 1;
}

// Whether a tiled kernel built for head dims up to max_dim (see dispatch_tile_dim) handles q
// (float16/bfloat16, its head dim), this window (<= 31: kMaxRanges), this grid's launch
// (n_cells + 1 blocks by H) and q's device (compute capability >= 8.0, mma.sync bf16).
inline bool tiled_supported(const at::Tensor& q, int64_t window, int64_t n_cells,
                            int64_t max_dim) {
  const auto dt = q.scalar_type();
  const int64_t C = q.size(2);
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const bool dim_ok = C == 16 || C == 32 || C == 48 || C == 64 ||
                      (max_dim >= 128 && (C == 96 || C == 128));
  if (!dim_ok || window > 31) return false;
  if (n_cells >= (int64_t{1} << 31) - 1 || q.size(1) > 65535) return false;
  return at::cuda::getDeviceProperties(q.get_device())->major >= 8 &&
         mma_code_loaded(q.get_device());
}

// The tiled kernels pay off once a window holds many keys: a 16-query tile and 64-key chunks
// are mostly padding for small windows. Expected keys per window = T * window^2 / n_cells
// (all cells, empty ones included). Measured on an H100 with strips of cells (bf16, H = 8,
// C = 48, benchmarks/results/timing_cuda_nvidia-h100_2026-12-15_strips.json): at 12.5 expected
// keys (2x) the tiled forward took 0.229 ms against the warp kernel's 0.191 ms, at 50 (4x)
// 1.10 against 1.73 ms, at 567 (1M) 36.5 against 196 ms; the tiled backward 2.77 against
// 2.58 ms at 4x and 120 against 295 ms at 1M. With the backward's chunks taken in parts of
// 32 keys (change 14) the tiled backward took 2.30 against the warp kernel's 2.61 ms at 4x
// (H100, benchmarks/results/device_nvidia-h100_2026-12-22_0642_all-tests-short/). So both
// switch at 32 keys.
constexpr int64_t kTiledFwdMinWindowKeys = 32;
constexpr int64_t kTiledBwdMinWindowKeys = 32;

inline bool large_windows(const at::Tensor& q, int64_t window, int64_t n_cells,
                          int64_t min_window_keys) {
  return q.size(0) * window * window >= min_window_keys * n_cells;
}

// Whether the environment variable `name` is set to `value` (read on every call: the kernel
// choice variables CROSSDEPTH_OPS_CUDA_FWD / _BWD may change between calls).
inline bool env_is(const char* name, const char* value) {
  const char* env = std::getenv(name);
  return env != nullptr && std::strcmp(env, value) == 0;
}

// The kernel choice of the auto entries: `env` (CROSSDEPTH_OPS_CUDA_FWD or _BWD) = "warp" or
// "tiled" forces one ("tiled" where it is not supported keeps the warp kernel); unset or
// "auto" takes the tiled kernel once a window expects min_window_keys keys or more.
inline bool use_tiled(const char* env, const at::Tensor& q, int64_t window, int64_t n_cells,
                      int64_t max_dim, int64_t min_window_keys) {
  if (env_is(env, "warp") || !tiled_supported(q, window, n_cells, max_dim)) return false;
  return env_is(env, "tiled") || large_windows(q, window, n_cells, min_window_keys);
}

// Dynamic shared memory of a tiled kernel with `heads` heads per block and head dim C: two
// staged chunks (K and V in the forward and the dQ pass, Q and dO in the dK/dV pass); the
// pipelined kernels take twice this.
constexpr size_t tiled_smem_bytes(int64_t C, int heads) {
  return static_cast<size_t>(2) * heads * head_stride(C) * 2;  // 16-bit elements
}

// Lets `kernel` launch with `bytes` of dynamic shared memory: where its static and dynamic
// shared memory together pass the default 48 KB a kernel must opt in, once per device
// (`done`: a bit per device, one variable per kernel; devices past 63 opt in on every call).
// It opts in whatever `bytes` is, since its static arrays count against the same 48 KB (a
// pipelined forward with 4 heads forced at C = 16 takes exactly 48 KB of dynamic memory
// besides 4 KB of static arrays: refused at launch as an invalid argument without it).
template <typename Kernel>
inline void allow_dynamic_smem(Kernel kernel, size_t bytes, int device,
                               std::atomic<uint64_t>& done) {
  if (bytes == 0) return;
  const uint64_t bit = device >= 0 && device < 64 ? uint64_t{1} << device : 0;
  if (bit != 0 && (done.load(std::memory_order_relaxed) & bit) != 0) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(bytes)));
  done.fetch_or(bit, std::memory_order_relaxed);
}

// Which tiled kernel a layout is for: the forward, or the two backward passes (dQ, dK/dV).
enum class TiledKernel { kForward, kBackward };

// Warps per block W of the tiled kernels, chosen in tiled_layout: 8 for the forward where its
// strips hold several cells (S > 1), else 4 (the backward passes always 4 by default);
// CROSSDEPTH_OPS_CUDA_TILED_WARPS=4|8 forces one for all of them (read on every call; any
// other value keeps the defaults). A block runs its (16-row tile, head) units W at a time and
// stages the window's chunks once per W units, so with 8 warps a strip of up to twice the
// rows (or heads) stages its window once. Measured on an H200 at 4x (bf16, H = 8, C = 48,
// benchmarks/results/timing_cuda_nvidia-h200_2026-12-15_2225_w8.json): the forward took
// 0.94 ms with 8 warps against 1.11 ms with 4, the backward 3.58 against 2.85 ms (its dQ pass
// holds 167 registers a thread, so one 8-warp block fits an SM where three 4-warp ones did).
// Where a strip is one cell (S = 1: the dense windows of 1M) its window serves one cell, so 8
// warps save no staging (H100 at 1M, bf16, H = 8, C = 48, benchmarks/results/
// timing_cuda_nvidia-h100_2026-12-21_1812_w8patch.json: 37.7 ms with 8 warps, S = 1, G = 4,
// against 36.7 ms with 4, S = 1, G = 2; at 4x, S = 8: 0.95 against 1.14 ms).
// The result does not depend on W (same chunks, same order, same arithmetic per row and head).
// Returns the forced W, or 0 for the layout's default.
inline int forced_tiled_warps() {
  if (env_is("CROSSDEPTH_OPS_CUDA_TILED_WARPS", "4")) return 4;
  if (env_is("CROSSDEPTH_OPS_CUDA_TILED_WARPS", "8")) return 8;
  return 0;
}

// Whether a tiled kernel (the forward, or both backward passes) pipelines its staging: chunk
// c + 1's rows load through cp.async into a second buffer while chunk c's products run, and
// chunk c + 2's tokens are staged after them, so a chunk's gathers overlap the tensor-core work
// (ncu at 4x, H200: a third of the forward's stall cycles were barriers and as many global
// loads). The plain staging also costs two barriers a chunk (three before change 22, which
// stages its rows through stage_chunk_rows_direct). The same chunks in the same order:
// results are bit-identical. By default on for the backward passes and for the forward where
// its strips are one cell (S = 1, windows of many chunks), never in sorted space; measured on
// an H200 (bf16, H = 8, C = 48, benchmarks/results/timing_cuda_nvidia-h200_2026-12-21_2316_
// pipe.json, pipelined against plain): 1M backward 89.2 against 116.7 ms, 1M forward (S = 1)
// 33.2 against 34.8 ms, 4x backward 2.72 against 2.73 ms, and the 4x forward (S = 8, one or
// two chunks per window, G = 2 for the two buffers instead of 4) 0.97 against 0.89 ms, so
// there it stays off. With change 22 (H200, 2026-12-23, benchmarks/results/device_nvidia-
// h200_2026-12-23_1552_ab-direct_rows): 4x forward plain 0.770-0.772 against pipelined
// 0.880-0.883 ms, 4x backward plain 2.29-2.33 against pipelined 1.92-2.00 ms, so the defaults
// stand. CROSSDEPTH_OPS_CUDA_TILED_PIPE=1 or 0 forces it on or off (read on
// every call; sorted space stays unpipelined).
inline bool tiled_sorted();
inline bool tiled_pipelined(TiledKernel kernel, int strip) {
  if (tiled_sorted() || env_is("CROSSDEPTH_OPS_CUDA_TILED_PIPE", "0")) return false;
  if (env_is("CROSSDEPTH_OPS_CUDA_TILED_PIPE", "1")) return true;
  return kernel == TiledKernel::kBackward || strip == 1;
}

// Cells per strip S of the tiled kernels (forward and both backward passes; see Strip). A
// block takes one strip, so S cells share one staged window: (S + 2r)(2r + 1) window cells
// instead of S (2r + 1)^2, and a strip of S sparse cells fills 16-row tiles that one cell
// would leave mostly empty. S from the mean occupancy T / n_cells (host values, no sync): the
// largest of 8, 4, 2 whose strips hold at most 2 W tokens on average in the forward (8 with
// W = 4 warps per block, 16 with 8) and 4 W in the backward passes, else 1; a strip's window
// must fit around the cylinder (S + 2r <= n_theta), else S = 1. The backward's 4 W: on an
// H100 at 4x (bf16, H = 8, C = 48, 2 tokens a cell, W = 4, chunks taken in parts of 32 keys;
// benchmarks/results/device_nvidia-h100_2026-12-22_0642_all-tests-short/timing_cuda.json)
// the backward took 2.03 ms with S = 8 against 2.30 with S = 4 and 2.47 with S = 16
// (pipelined, the default; plain, as in sorted space or with CROSSDEPTH_OPS_CUDA_TILED_PIPE=0,
// it took 2.63 with S = 8 against 2.29 with S = 4, but one rule for both keeps sorted space
// bit-identical to token space).
// CROSSDEPTH_OPS_CUDA_TILED_STRIP=1..16 forces one (tests, benchmarks; read on every call,
// clamped to what fits). Results depend on S only through the order of the window's keys in
// the online softmax (within the low-precision tolerance; deterministic for each S).
inline int tiled_strip_cells(int64_t T, const WindowGeom& g, int warps, TiledKernel kernel) {
  int strip = 1;
  const char* env = std::getenv("CROSSDEPTH_OPS_CUDA_TILED_STRIP");
  const int forced = env != nullptr ? std::atoi(env) : 0;
  if (forced >= 1 && forced <= 16) {
    strip = forced;
  } else if (g.n_cells > 0) {
    const int64_t per_warp = kernel == TiledKernel::kBackward ? 4 : 2;
    for (int s = 8; s >= 2; s /= 2) {
      if (T * s <= per_warp * warps * g.n_cells) {
        strip = s;
        break;
      }
    }
  }
  while (strip > 1 && strip + 2 * g.r > g.n_theta) --strip;
  return strip;
}

// Heads per block G (1, 2 or 4) of the tiled kernels (forward and both backward passes). A
// block's W warps take (16-row tile, head) units; with G heads a strip of up to 16 W / G
// tokens keeps all W warps busy and stages each chunk's tokens once for G heads instead of
// once per head. G is set from the mean strip occupancy S T / n_cells (host values, no sync):
// 4 when a strip's tokens fit W / 4 tiles, 2 for W / 2, else 1; no more than H needs, at
// most 2 for C > 64 (shared memory), and with `pipe` (tiled_pipelined) at most 2, 1 for
// C > 64. The pipelined forward with 4 warps a block also halves G until its two buffers take
// at most kPipeFwdSmemBytes, so that the 4 blocks an SM its registers are budgeted for at
// C <= 48 (tile_min_blocks) fit in shared memory: at C = 48 G = 1 (two buffers, 28.4 KiB;
// with G = 2, 56.8 KiB and about 5 KiB of static arrays held an SM to 3 blocks); at C = 32
// G = 2 fits. H100 at 1M (bf16, H = 8, C = 48, S = 1, 2026-12-22, benchmarks/results/
// device_nvidia-h100_2026-12-22_0920_tiled-verify-bwd_chunk32/timing_cuda.json, the forward
// unchanged by that patch): the forward took 28.6 ms with G = 1 against 33.1 ms with G = 2.
// The backward passes, whose registers allow 3 blocks only, keep G = 2. All unless forced.
// The result does not depend on G (same chunks, same order, same arithmetic per row and
// head). CROSSDEPTH_OPS_CUDA_TILED_HEADS=1|2|4 forces one (tests, benchmarks; read on every
// call).
constexpr size_t kPipeFwdSmemBytes = 48 * 1024;
inline int tiled_heads_per_block(int64_t T, int64_t H, int64_t C, int64_t n_cells, int strip,
                                 int warps, bool pipe, TiledKernel kernel) {
  int heads = 1;
  const char* env = std::getenv("CROSSDEPTH_OPS_CUDA_TILED_HEADS");
  if (env != nullptr && (std::strcmp(env, "1") == 0 || std::strcmp(env, "2") == 0 ||
                         std::strcmp(env, "4") == 0)) {
    heads = env[0] - '0';
  } else if (n_cells > 0) {
    const int64_t tiles =
        (T * strip + n_cells * kRowsPerWarp - 1) / (n_cells * kRowsPerWarp);
    heads = tiles <= warps / 4 ? 4 : tiles <= warps / 2 ? 2 : 1;
    while (heads > 1 && heads / 2 >= H) heads /= 2;  // no block of mostly absent heads
    // pipelined (two staged chunks in flight): at most 2 heads (1 for C > 64) keep a block's
    // shared memory where one buffer of 4 (2) heads was
    const int pipe_max = C > 64 ? 1 : 2;
    if (pipe && heads > pipe_max) heads = pipe_max;
    if (pipe && kernel == TiledKernel::kForward && warps == 4 && tile_min_blocks(C, 4) == 4) {
      while (heads > 1 && 2 * tiled_smem_bytes(C, heads) > kPipeFwdSmemBytes) heads /= 2;
    }
  }
  if (C > 64 && heads > 2) heads = 2;
  return heads;
}

// The launch layout of the tiled kernels: S cells per strip, strips per grid row, strips in
// all (blocks along x, plus one block for the tokens off the grid), G heads per block and W
// warps per block, for the tiled forward or the backward passes (`kernel`: W differs).
struct TiledLayout {
  int strip;
  FastDiv strips_per_row;  // .d the strips per row
  int64_t n_strips;
  int heads;
  int warps;
  bool pipe;  // the staging pipelined (tiled_pipelined)
};

inline TiledLayout tiled_layout(int64_t T, int64_t H, int64_t C, const WindowGeom& g,
                                TiledKernel kernel) {
  TiledLayout l{};
  const int forced = forced_tiled_warps();
  l.warps = forced != 0 ? forced : kernel == TiledKernel::kForward ? 8 : 4;
  l.strip = tiled_strip_cells(T, g, l.warps, kernel);
  // Unforced, one-cell strips take 4 warps (see forced_tiled_warps). S = 1 with 8 warps is
  // S = 1 with 4 too (4 warps allow fewer tokens per strip, and a forced or clamped S is the
  // same for both), so only W and then G change.
  if (forced == 0 && l.strip == 1) l.warps = 4;
  l.strips_per_row = make_fastdiv((g.n_theta + l.strip - 1) / l.strip);
  l.n_strips = g.n_cells / g.n_theta * l.strips_per_row.d;
  l.pipe = tiled_pipelined(kernel, l.strip);
  l.heads = tiled_heads_per_block(T, H, C, g.n_cells, l.strip, l.warps, l.pipe, kernel);
  return l;
}

// Calls fn(std::integral_constant<int, G>) for the layout's heads per block G.
template <typename Fn>
void dispatch_tile_heads(const TiledLayout& layout, Fn&& fn) {
  switch (layout.heads) {
    case 4: return fn(std::integral_constant<int, 4>{});
    case 2: return fn(std::integral_constant<int, 2>{});
    default: return fn(std::integral_constant<int, 1>{});
  }
}

// Calls fn(TypeTag<scalar_t>, std::integral_constant<int, C>, std::integral_constant<int, G>)
// for dtype (float16 | bfloat16), the head dim C (dispatch_tile_dim<MaxC>) and the layout's
// heads per block G: the dispatch of every tiled launch.
template <int MaxC, typename Fn>
void dispatch_tiled(at::ScalarType dtype, int64_t C, const TiledLayout& layout, Fn&& fn) {
  dispatch_half_types(dtype, [&](auto tag) {
    dispatch_tile_dim<MaxC>(C, [&](auto cc) {
      dispatch_tile_heads(layout, [&](auto heads) { fn(tag, cc, heads); });
    });
  });
}

// Whether the tiled kernels run in sorted space (SortedSide): CROSSDEPTH_OPS_CUDA_TILED_SORTED
// = 1 on, 0 off (read on every call); unset: off.
inline bool tiled_sorted() {
  const char* env = std::getenv("CROSSDEPTH_OPS_CUDA_TILED_SORTED");
  return env != nullptr && std::strcmp(env, "1") == 0;
}

// The gathers of sorted space, one launch on the current stream: for every sorted position
// p < T, ys1[p] = y1[order[p]] and ys2[p] = y2[order[p]] ((T, H, C) rows, 16-byte aligned,
// C % 8 == 0), and, where the outputs are defined, img[p], col[p] (cell mod n_theta, 0 for
// invalid tokens), lse_s[p] and delta_s[p] ((T, H) rows).
void sorted_gather(const at::Tensor& y1, const at::Tensor& y2, const at::Tensor& order,
                   const at::Tensor& image_id, const at::Tensor& cell, int64_t n_theta,
                   const at::Tensor& lse, const at::Tensor& delta, at::Tensor& ys1,
                   at::Tensor& ys2, at::Tensor& img, at::Tensor& col, at::Tensor& lse_s,
                   at::Tensor& delta_s);

// The raw tiled ops' error where tiled_supported says no.
inline void check_tiled_supported(const char* op, const at::Tensor& q, int64_t window,
                                  int64_t n_cells, int64_t max_dim) {
  TORCH_CHECK(tiled_supported(q, window, n_cells, max_dim), op,
              ": needs float16/bfloat16 q, k, v, C in {16, 32, 48, 64",
              max_dim >= 128 ? ", 96, 128" : "",
              "}, window <= 31, fewer than 2^31 - 1 cells, at most 65535 heads and sm_80+ code "
              "on a GPU of compute capability >= 8.0; got dtype ",
              q.scalar_type(), ", C = ", q.size(2), ", window = ", window);
}

// A 16-byte aligned contiguous copy (the kernels read rows as 16-byte vectors).
inline at::Tensor aligned_contiguous(const at::Tensor& t) {
  at::Tensor c = t.contiguous();
  if (reinterpret_cast<uintptr_t>(c.data_ptr()) % 16 != 0) c = c.clone();
  return c;
}

// The tiled kernels' entry points on validated inputs (the public *_tiled_cuda ops validate,
// then call these; windowed_attention_fwd/bwd_cuda call them directly).
std::tuple<at::Tensor, at::Tensor> attention_fwd_tiled(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    const WindowGeom& g, bool exclude_same_image, double scale);
std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd_tiled(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    const WindowGeom& g, bool exclude_same_image, double scale);

// Head dims the tiled kernels are built for.
constexpr int64_t kFwdMaxDim = 128;
constexpr int64_t kBwdMaxDim = 64;  // the dK/dV pass holds two accumulators per row

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
