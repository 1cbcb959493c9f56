// Block building blocks of the tiled kernels (tiled_fwd.cuh, tiled_bwd.cuh): a warp's rows and
// their A fragments, the candidate mask of a chunk, the staging of a chunk's tokens and rows
// into shared memory (plain or pipelined), the two tensor-core products and the row stores.
// Tile sizes and strides: layout.h; PTX: ptx.cuh; the window's ranges: tile_window.cuh.
#pragma once

#include <cstdint>
#include <limits>

#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/ptx.cuh"
#include "cuda/tile_window.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// The row stride of a staged (kKeyChunk, C) tile (layout.h row_stride).
template <int C>
constexpr int kLd = static_cast<int>(row_stride(C));

// The head stride of the staged tiles (layout.h head_stride).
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
// tests are evaluated without short-circuit, so no load is predicated per entry: about 200
// instructions a warp and chunk where a predicated load and a conditional set per entry took
// about 450 (sm_90), and measured faster for both the forward and the backward at 4x.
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

// The element offset (s * H + h0) * C of head h0 of token s of a (T, H, C) tensor, or -1 for
// no row (s < 0, past the window): what the pipelined token stagers put in sRow and the row
// stager adds a vector's place to.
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
// token order[p] and issues its 16-byte vectors through cp.async (zeros past the window);
// the caller commits the group and waits before its barrier. So the rows need no barrier
// after the chunk's tokens are staged, and their loads wait on one dependent load (order)
// instead of the token stager's two (order, then cell and camera) and a barrier. Key of a
// thread: lane % KPW of its warp's KPW = 64 / W keys; its TPK = 32 / KPW lanes of that key
// take vectors sub, sub + TPK, ... (sub = lane / KPW), so a phase of 8 lanes stores 8 keys'
// vector (row stride kLd<C>: distinct banks) and the TPK lanes of a key read TPK adjacent
// vectors of its row.
template <typename scalar_t, int C, int G, int kThreads>
__device__ __forceinline__ void stage_chunk_rows_direct(int64_t k0, int64_t n_keys,
                                                        const int64_t* begin,
                                                        const int64_t* start,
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
    s = order[p];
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
// vectors adds its place to it (one 64-bit add instead of computing (s * H + h0 + hh) * C for
// every vector, which showed in the profile of the backward passes). One key's heads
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

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
