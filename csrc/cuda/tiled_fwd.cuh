// The tiled forward's kernel and its launches (windowed_attention_fwd_tiled.cu has the design
// and the host code): included once per warps-per-block W by windowed_attention_fwd_tiled.cu
// (W = 4) and windowed_attention_fwd_tiled_w8.cu (W = 8), so the two sets of kernels compile
// in parallel; each translation unit instantiates only its own W.
#pragma once

#include <ATen/ATen.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <atomic>
#include <cstdint>
#include <limits>

#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tile_blocks.cuh"
#include "cuda/tiled_host.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// What the tiled forward launches with, validated and prepared by attention_fwd_tiled: q, k,
// v 16-byte aligned contiguous, the grid's tensors contiguous.
struct FwdTiledArgs {
  const at::Tensor& q;
  const at::Tensor& k;
  const at::Tensor& v;
  const at::Tensor& cell;
  const at::Tensor& image_id;
  const at::Tensor& order;
  const at::Tensor& offsets;
  const WindowGeom& g;
  const TiledLayout& layout;
  bool exclude_same_image;
  double scale;
  at::Tensor& out;
  at::Tensor& lse;
};

// The launches for layout.warps = 4 and 8 (one translation unit each).
void launch_fwd_tiled_w4(const FwdTiledArgs& a);
void launch_fwd_tiled_w8(const FwdTiledArgs& a);

}  // namespace tile

namespace {

using namespace tile;

// Fragment layouts: cuda/ptx.cuh; the building blocks: cuda/tile_blocks.cuh. PIPE: the staging
// pipelined (layout.h tiled_pipelined): two buffers of staged rows, three of chunk tokens.
template <typename scalar_t, int C, int G, int W, bool PIPE>
__global__ void __launch_bounds__(W * kWarpSize, tile_min_blocks(C, W))
    attention_fwd_tiled_kernel(const scalar_t* __restrict__ q, const scalar_t* __restrict__ k,
                               const scalar_t* __restrict__ v,
                               const int64_t* __restrict__ cell,
                               const int64_t* __restrict__ image_id,
                               const int64_t* __restrict__ order,
                               const int64_t* __restrict__ offsets, int64_t T, int64_t H,
                               WindowGeom g, int strip, FastDiv strips_per_row,
                               int64_t n_strips, bool exclude_same_image, float scale_log2,
                               scalar_t* __restrict__ out,
                               float* __restrict__ lse) {
  static_assert(C % 16 == 0 && C <= 128, "C must be a multiple of 16, at most 128");
  constexpr int NT = C / 8;          // n-tiles of the output
  constexpr int NS = kKeyChunk / 8;  // n-tiles of the scores of one chunk
  constexpr int kHeadTile = kHeadStride<C>;  // elements of one head's staged chunk
  constexpr float kNegInf = -std::numeric_limits<float>::infinity();

  constexpr int NR = PIPE ? 2 : 1;  // buffers of staged rows
  constexpr int NB = PIPE ? 3 : 1;  // buffers of chunk tokens
  // sK[NR][G] tiles of kHeadStride<C> elements ([kKeyChunk][kLd<C>] and padding), then sV
  // likewise (dynamic: G = 4 passes 48 KB at C = 48).
  extern __shared__ __align__(16) unsigned char tiled_smem[];
  scalar_t* const sK = reinterpret_cast<scalar_t*>(tiled_smem);
  scalar_t* const sV = sK + NR * G * kHeadTile;
  __shared__ int64_t sRow[NB][kKeyChunk];  // pipelined: the keys' row_offset (stage_chunk_rows)
  __shared__ __align__(kChunkAlign) int64_t sImg[NB][kKeyChunk];  // chunk_mask: aligned
  __shared__ __align__(kChunkAlign) int sCol[NB][kKeyChunk];
  __shared__ int64_t sBegin[kMaxRanges];
  __shared__ int64_t sStart[kMaxRanges + 1];
  __shared__ int sRanges;

  const int64_t b = blockIdx.x;
  const int64_t h0 = static_cast<int64_t>(blockIdx.y) * G;  // the block's first head
  const int n_heads = static_cast<int>(H - h0 < G ? H - h0 : G);
  const int tid = threadIdx.x;
  const int warp = tid / kWarpSize;
  const int lane = tid % kWarpSize;
  const int gid = lane >> 2;
  const int tig = lane & 3;

  if (b == n_strips) {  // tokens off the grid: out = 0, lse = -inf
    for (int hh = 0; hh < n_heads; ++hh) {
      zero_off_grid<scalar_t, C, W * kWarpSize>(offsets, order, g.n_cells, T, H, h0 + hh, out,
                                               nullptr, lse, kNegInf);
    }
    return;
  }
  const Strip st = strip_of(b, strip, strips_per_row, g);
  const WindowRows w = strip_rows(st, g);
  // Warp 0's lanes read the window's row bounds (lanes of the other warps read none), in the
  // same round of loads as the strip's own range.
  const LaneRanges bounds = window_bounds(w, offsets, warp == 0 ? lane : kWarpSize);
  const int64_t qb = offsets[st.c0];
  const int64_t qe = offsets[st.c0 + st.n];
  if (qb == qe) return;  // block-uniform: nothing to do for an empty strip
  const int len1 = cell_window_len(g);

  // Work units: (16-query tile, head) pairs (tile_units); every pass stages each chunk's keys
  // once for the block's G heads. A unit's query tokens and A fragments are loaded by
  // load_rows; the first pass's before the barrier below, so that they are in flight while
  // warp 0 stores the ranges.
  const int64_t n_units = tile_units(qb, qe, n_heads);
  TileUnit u = tile_unit(0, warp, n_units, n_heads, qb);
  RowTokens rt;
  uint32_t qa[C / 16][4];
  const auto load_rows = [&]() {
    rt = row_tokens(u.w0, qe, u.active, gid, order, image_id, cell, st.c0);
    load_a<scalar_t, C>(q, rt, H, h0 + u.hh, tig, qa);
  };
  load_rows();
  if (warp == 0) store_window_ranges(bounds, lane, sBegin, sStart, &sRanges);
  __syncthreads();
  const int64_t n_keys = sStart[sRanges];

  for (int64_t u0 = 0; u0 < n_units; u0 += W) {
    if (u0 > 0) {
      u = tile_unit(u0, warp, n_units, n_heads, qb);
      load_rows();
    }
    const bool active = u.active;  // warp-uniform
    const int64_t h = h0 + u.hh;
    float o[NT][4];
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) o[nt][e] = 0.0f;
    }
    float m[2] = {kNegInf, kNegInf};
    float l[2] = {0.0f, 0.0f};

    // Chunk c's products for this warp's unit, from the staged rows sKh, sVh of its head and
    // the chunk tokens' columns and cameras.
    const auto consume = [&](const scalar_t* sKh, const scalar_t* sVh, const int* col_b,
                             const int64_t* img_b) {
      if (!active) return;
      // Which of the warp's pairs are candidates (cell window by column, other camera).
      const uint32_t okbits = chunk_mask(rt, col_b, img_b, len1, exclude_same_image, tig);
      if (!__any_sync(0xffffffffu, okbits != 0u)) return;  // nothing for these 16 rows

      // Scores of the warp's 16 queries against the chunk's 64 keys.
      float sc[NS][4];
      mma_rows_t<scalar_t, C>(qa, sKh, gid, tig, sc);
      // Mask and scale into the exp2 domain.
      float mx[2] = {kNegInf, kNegInf};
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int r = e >> 1;
          const bool ok = (okbits >> (nt * 4 + e)) & 1u;
          sc[nt][e] = ok ? sc[nt][e] * scale_log2 : kNegInf;
          mx[r] = fmaxf(mx[r], sc[nt][e]);
        }
      }
      float ref[2];
#pragma unroll
      for (int r = 0; r < 2; ++r) {
        mx[r] = fmaxf(mx[r], __shfl_xor_sync(0xffffffffu, mx[r], 1));
        mx[r] = fmaxf(mx[r], __shfl_xor_sync(0xffffffffu, mx[r], 2));
        const float m_new = fmaxf(m[r], mx[r]);
        ref[r] = m_new == kNegInf ? 0.0f : m_new;  // no (-inf) - (-inf)
        const float corr = exp2f(m[r] - ref[r]);
        l[r] *= corr;
#pragma unroll
        for (int nt = 0; nt < NT; ++nt) {
          o[nt][2 * r] *= corr;
          o[nt][2 * r + 1] *= corr;
        }
        m[r] = m_new;
      }
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const float p = exp2f(sc[nt][e] - ref[e >> 1]);
          sc[nt][e] = p;
          l[e >> 1] += p;
        }
      }
      mma_p_rows<scalar_t, C>(sc, sVh, gid, tig, o);  // O += P V
    };
    const auto rows_k = [&](int buf) { return sK + (buf * G + u.hh) * kHeadTile; };
    const auto rows_v = [&](int buf) { return sV + (buf * G + u.hh) * kHeadTile; };

    if constexpr (PIPE) {
      const int64_t n_chunks = (n_keys + kKeyChunk - 1) / kKeyChunk;
      for_each_chunk_pipelined(
          n_chunks,
          [&](int64_t c, int nb) {
            if (tid < kKeyChunk) {
              const int64_t s = stage_chunk_token(tid, c * kKeyChunk, n_keys, order, image_id,
                                                  cell, sBegin, sStart, w.a, g.theta, sImg[nb],
                                                  sCol[nb]);
              sRow[nb][tid] = row_offset<C>(s, H, h0);
            }
          },
          [&](int nb, int buf) {
            stage_chunk_rows<scalar_t, C, G, W * kWarpSize>(
                sRow[nb], k, v, n_heads, sK + buf * G * kHeadTile, sV + buf * G * kHeadTile);
            cp_async_commit();
          },
          [&](int nb, int buf) { consume(rows_k(buf), rows_v(buf), sCol[nb], sImg[nb]); });
    } else {
      // the rows first (each thread through its key's own position), then the chunk tokens'
      // columns and cameras while they are in flight; one barrier for both
      for_each_chunk_plain(
          n_keys,
          [&](int64_t k0) {
            stage_chunk_rows_direct<scalar_t, C, G, W * kWarpSize>(
                k0, n_keys, sBegin, sStart, order, k, v, H, h0, n_heads, sK, sV);
          },
          [&](int64_t k0) {
            if (tid < kKeyChunk) {
              stage_chunk_token(tid, k0, n_keys, order, image_id, cell, sBegin, sStart, w.a,
                                g.theta, sImg[0], sCol[0]);
            }
          },
          [&] { consume(rows_k(0), rows_v(0), sCol[0], sImg[0]); });
    }
    if (!active) continue;
    float inv[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      l[r] += __shfl_xor_sync(0xffffffffu, l[r], 1);
      l[r] += __shfl_xor_sync(0xffffffffu, l[r], 2);
      inv[r] = l[r] > 0.0f ? 1.0f / l[r] : 0.0f;
    }
    reload_row_tokens(rt, u.w0, gid, order);
    store_rows<scalar_t, C>(out, rt, H, h, tig, o, inv);
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      if (rt.ok[r] && tig == 0) {
        lse[rt.tok[r] * H + h] =
            l[r] > 0.0f ? (m[r] + log2f(l[r])) * 0.69314718055994531f : kNegInf;
      }
    }
  }
}

template <typename scalar_t, int C, int G, int W, bool PIPE>
void launch_fwd_tiled(const FwdTiledArgs& a) {
  const int64_t T = a.q.size(0), H = a.q.size(1);
  const dim3 grid(static_cast<unsigned>(a.layout.n_strips + 1),
                  static_cast<unsigned>((H + G - 1) / G));
  const auto kernel = attention_fwd_tiled_kernel<scalar_t, C, G, W, PIPE>;
  const size_t smem = tiled_smem_bytes(C, G) * (PIPE ? 2 : 1);
  static std::atomic<uint64_t> smem_opted{0};
  allow_dynamic_smem(kernel, smem, a.q.get_device(), smem_opted);
  kernel<<<grid, W * kWarpSize, smem, at::cuda::getCurrentCUDAStream()>>>(
      a.q.data_ptr<scalar_t>(), a.k.data_ptr<scalar_t>(), a.v.data_ptr<scalar_t>(),
      a.cell.data_ptr<int64_t>(), a.image_id.data_ptr<int64_t>(), a.order.data_ptr<int64_t>(),
      a.offsets.data_ptr<int64_t>(), T, H, a.g, a.layout.strip, a.layout.strips_per_row,
      a.layout.n_strips, a.exclude_same_image,
      static_cast<float>(a.scale * 1.4426950408889634),  // log2(e)
      a.out.data_ptr<scalar_t>(), a.lse.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// The kernel of W warps per block for a's dtype, head dim and heads per block.
template <int W>
void launch_fwd_tiled_for(const FwdTiledArgs& a) {
  dispatch_tiled<kFwdMaxDim>(a.q.scalar_type(), a.q.size(2), a.layout,
                             [&](auto tag, auto cc, auto heads) {
    using scalar_t = typename decltype(tag)::type;
    constexpr int C = decltype(cc)::value;
    constexpr int G = decltype(heads)::value;
    // the pipelined kernel wherever its two buffers fit (tiled_heads_per_block keeps G <= 2
    // for C > 64)
    if constexpr (C <= 64 || G <= 2) {
      if (a.layout.pipe) return launch_fwd_tiled<scalar_t, C, G, W, true>(a);
    }
    launch_fwd_tiled<scalar_t, C, G, W, false>(a);
  });
}

}  // namespace
}  // namespace cuda
}  // namespace crossdepth_ops
