// The tiled backward's kernel and its launches (windowed_attention_bwd_tiled.cu has the design
// and the host code). Four warps a block (layout.h tiled_layout: more warps hold too many
// registers for the dQ pass to keep several blocks an SM).
#pragma once

#include <ATen/ATen.h>

#include <atomic>
#include <cstdint>
#include <limits>
#include <type_traits>

#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tile_blocks.cuh"
#include "cuda/tiled_host.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// One pass of the tiled backward, prepared by attention_bwd_tiled: kv = false the dQ pass
// (x1 = q, x2 = dO as rows, y1 = k, y2 = v as chunks, g1 = dq, g2 null; o = out, from which
// with dO it computes its rows' D and writes them into delta), kv = true the dK/dV pass
// (x1 = k, x2 = v, y1 = q, y2 = dO, g1 = dk, g2 = &dv, o null; reads delta).
struct BwdPassArgs {
  const at::Tensor& x1;
  const at::Tensor& x2;
  const at::Tensor& y1;
  const at::Tensor& y2;
  const at::Tensor& lse;
  const at::Tensor* o;
  at::Tensor& delta;
  const at::Tensor& cell;
  const at::Tensor& image_id;
  const at::Tensor& order;
  const at::Tensor& offsets;
  const WindowGeom& g;
  const TiledLayout& layout;
  bool exclude_same_image;
  double scale;
  at::Tensor& g1;
  at::Tensor* g2;
  bool kv;
};

}  // namespace tile

namespace {

using namespace tile;

// Keys of a chunk that a warp's products take at once (a part; 16, 32 or 64). The score and
// dS tiles of a part hold NK / 2 registers a thread each: with parts of 32 keys the dK/dV
// pass at C = 48 needs 167 registers a thread where the whole chunk took 234 (sm_90, bf16,
// pipelined, ptxas; 3 blocks of 4 warps an SM instead of 2), the dQ pass 163 where it took
// 168. The parts go in key order, so the results are bit-identical for every NK.
constexpr int kBwdPartKeys = 32;

// KV = false: the dQ pass (x1 = q, x2 = dO for rows; y1 = k, y2 = v staged; row stats).
// KV = true:  the dK/dV pass (x1 = k, x2 = v for rows; y1 = q, y2 = dO staged; column stats).
// PIPE: the staging pipelined as in the forward (layout.h tiled_pipelined): two buffers of
// staged rows, three of chunk tokens (with the KV pass's lse and D).
template <typename scalar_t, int C, bool KV, int G, int W, bool PIPE>
__global__ void __launch_bounds__(W * kWarpSize)
    attention_bwd_tiled_kernel(const scalar_t* __restrict__ x1, const scalar_t* __restrict__ x2,
                               const scalar_t* __restrict__ y1, const scalar_t* __restrict__ y2,
                               const float* __restrict__ lse,
                               const scalar_t* __restrict__ o, float* __restrict__ delta,
                               const int64_t* __restrict__ cell,
                               const int64_t* __restrict__ image_id,
                               const int64_t* __restrict__ order,
                               const int64_t* __restrict__ offsets, int64_t T, int64_t H,
                               WindowGeom g, int strip, FastDiv strips_per_row,
                               int64_t n_strips, bool exclude_same_image, float scale,
                               scalar_t* __restrict__ g1, scalar_t* __restrict__ g2) {
  static_assert(C % 16 == 0 && C <= kBwdMaxDim, "C must be a multiple of 16, at most 64");
  constexpr int NT = C / 8;
  constexpr int NK = kBwdPartKeys;
  constexpr float kLog2e = 1.4426950408889634f;
  constexpr int kHeadTile = kHeadStride<C>;  // elements of one head's staged chunk
  const float scale_log2 = scale * kLog2e;

  constexpr int NR = PIPE ? 2 : 1;  // buffers of staged rows
  constexpr int NB = PIPE ? 3 : 1;  // buffers of chunk tokens
  // sY1[NR][G] tiles of kHeadStride<C> elements ([kKeyChunk][kLd<C>] and padding), then sY2
  // likewise (dynamic: more than 48 KB for G = 4).
  extern __shared__ __align__(16) unsigned char tiled_smem[];
  scalar_t* const sY1 = reinterpret_cast<scalar_t*>(tiled_smem);
  scalar_t* const sY2 = sY1 + NR * G * kHeadTile;
  __shared__ int64_t sRow[NB][kKeyChunk];  // pipelined: the keys' row_offset (stage_chunk_rows)
  __shared__ __align__(kChunkAlign) int64_t sImg[NB][kKeyChunk];  // chunk_mask: aligned
  __shared__ __align__(kChunkAlign) int sCol[NB][kKeyChunk];
  __shared__ float sLse[NB][G][kKeyChunk];  // KV: lse of the chunk's queries (exp2 domain)
  __shared__ float sD[NB][G][kKeyChunk];    // KV: D of the chunk's queries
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

  if (b == n_strips) {  // tokens off the grid: zero gradients (and, dQ pass, D)
    for (int hh = 0; hh < n_heads; ++hh) {
      zero_off_grid<scalar_t, C, W * kWarpSize>(offsets, order, g.n_cells, T, H, h0 + hh, g1,
                                               g2, KV ? nullptr : delta, 0.0f);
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
  if (qb == qe) return;  // block-uniform: an empty strip
  const int len1 = cell_window_len(g);

  // Work units: (16-row tile, head) pairs (tile_units), one per warp per pass. A unit's rows
  // (tokens, A fragments, the dQ pass's lse and D) are loaded by load_rows; the first pass's
  // before the barrier below, so that they are in flight while warp 0 stores the ranges.
  const int64_t n_units = tile_units(qb, qe, n_heads);
  TileUnit u = tile_unit(0, warp, n_units, n_heads, qb);
  RowTokens rt;
  float rlse[2], rd[2];
  uint32_t a1[C / 16][4], a2[C / 16][4];
  const auto load_rows = [&]() {
    const int64_t h = h0 + u.hh;
    rt = row_tokens(u.w0, qe, u.active, gid, order, image_id, cell, st.c0);
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      rlse[r] = 0.0f;
      if (!KV && rt.ok[r]) rlse[r] = lse[rt.tok[r] * H + h] * kLog2e;
    }
    load_a<scalar_t, C>(x1, rt, H, h, tig, a1);
    load_a<scalar_t, C>(x2, rt, H, h, tig, a2);
    if (!KV) {
      // D = rowsum(dO * O) of the unit's rows, from dO's A fragments (a2) and O's loaded the
      // same way (so no separate D launch precedes the passes). Each thread sums its C / 4
      // channels of a row in a fixed order, then the row's four lanes (tig) are added by two
      // butterflies: the same bits for every block layout. The dK/dV pass reads these.
      uint32_t ao[C / 16][4];
      load_a<scalar_t, C>(o, rt, H, h, tig, ao);
      rd[0] = rd[1] = 0.0f;
#pragma unroll
      for (int ks = 0; ks < C / 16; ++ks) {
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          rd[j & 1] += dot2(a2[ks][j], ao[ks][j], static_cast<scalar_t*>(nullptr));
        }
      }
#pragma unroll
      for (int r = 0; r < 2; ++r) {
        rd[r] += __shfl_xor_sync(0xffffffffu, rd[r], 1);
        rd[r] += __shfl_xor_sync(0xffffffffu, rd[r], 2);
        if (rt.ok[r] && tig == 0) delta[rt.tok[r] * H + h] = rd[r];
      }
    }
  };
  load_rows();
  if (warp == 0) store_window_ranges(bounds, lane, sBegin, sStart, &sRanges);
  __syncthreads();
  const int64_t n_cols = sStart[sRanges];

  for (int64_t u0 = 0; u0 < n_units; u0 += W) {
    if (u0 > 0) {
      u = tile_unit(u0, warp, n_units, n_heads, qb);
      load_rows();
    }
    const bool active = u.active;  // warp-uniform
    const int hh = u.hh;
    const int64_t h = h0 + hh;
    float acc1[NT][4], acc2[NT][4];
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) acc1[nt][e] = acc2[nt][e] = 0.0f;
    }

    // Chunk c's products for this warp's unit, from the staged rows sY1h, sY2h of its head,
    // the chunk tokens' columns and cameras and (KV) their lse and D.
    const auto consume = [&](const scalar_t* sY1h, const scalar_t* sY2h, const int* col_b,
                             const int64_t* img_b, const float (*lse_b)[kKeyChunk],
                             const float (*d_b)[kKeyChunk]) {
      if (!active) return;
      const uint32_t okbits = chunk_mask(rt, col_b, img_b, len1, exclude_same_image, tig);
      // The chunk in parts of NK keys, in order (see kBwdPartKeys); a part with no pair in
      // these 16 rows is skipped (its terms would all be exact zeros).
#pragma unroll
      for (int part = 0; part < kKeyChunk / NK; ++part) {
        constexpr int kBits = NK / 8 * 4;  // okbits' bits of one part
        constexpr uint32_t kPartMask = kBits == 32 ? ~0u : (1u << (kBits % 32)) - 1u;
        const uint32_t bits = (okbits >> (part * kBits % 32)) & kPartMask;
        if (!__any_sync(0xffffffffu, bits != 0u)) continue;
        const int key0 = part * NK;
        float sc[NK / 8][4], dp[NK / 8][4];
        mma_rows_t<scalar_t, C, NK>(a1, sY1h + key0 * kLd<C>, gid, tig, sc);
        mma_rows_t<scalar_t, C, NK>(a2, sY2h + key0 * kLd<C>, gid, tig, dp);
        // P and dS (sc becomes P, dp becomes dS); masked pairs give exactly 0.
#pragma unroll
        for (int nt = 0; nt < NK / 8; ++nt) {
#pragma unroll
          for (int e = 0; e < 4; ++e) {
            const int r = e >> 1;
            const int key = key0 + nt * 8 + 2 * tig + (e & 1);
            const bool ok = (bits >> (nt * 4 + e)) & 1u;
            const float l2 = KV ? lse_b[hh][key] : rlse[r];
            const float d = KV ? d_b[hh][key] : rd[r];
            const float p = ok ? exp2f(sc[nt][e] * scale_log2 - l2) : 0.0f;
            sc[nt][e] = p;
            dp[nt][e] = p * (dp[nt][e] - d);
          }
        }
        // acc1 += dS Y1 (dQ += dS K, or dK += dS' Q); KV: acc2 += P Y2 (dV += P' dO).
        mma_p_rows<scalar_t, C, NK>(dp, sY1h + key0 * kLd<C>, gid, tig, acc1);
        if (KV) mma_p_rows<scalar_t, C, NK>(sc, sY2h + key0 * kLd<C>, gid, tig, acc2);
      }
    };
    // Thread tid < kKeyChunk: chunk k0's token tid into token buffer nb: its camera and
    // column, (PIPE) its rows' row_offset for stage_chunk_rows, (KV) its lse and D.
    const auto stage_tokens = [&](int64_t k0, int nb) {
      // s: the chunk token (-1 past the window)
      const int64_t s = stage_chunk_token(tid, k0, n_cols, order, image_id, cell, sBegin, sStart,
                                          w.a, g.theta, sImg[nb], sCol[nb]);
      if (PIPE) sRow[nb][tid] = row_offset<C>(s, H, h0);
      if (KV) {
        for (int j = 0; j < n_heads; ++j) {
          // a finite lse wherever a pair is unmasked (symmetry); 0 keeps masked lanes finite
          const float l = s >= 0 ? lse[s * H + h0 + j] : 0.0f;
          sLse[nb][j][tid] = l == -std::numeric_limits<float>::infinity() ? 0.0f : l * kLog2e;
          sD[nb][j][tid] = s >= 0 ? delta[s * H + h0 + j] : 0.0f;
        }
      }
    };
    const auto rows1 = [&](int buf) { return sY1 + (buf * G + hh) * kHeadTile; };
    const auto rows2 = [&](int buf) { return sY2 + (buf * G + hh) * kHeadTile; };

    if constexpr (PIPE) {  // as the forward (tile_blocks.cuh for_each_chunk_pipelined)
      const int64_t n_chunks = (n_cols + kKeyChunk - 1) / kKeyChunk;
      for_each_chunk_pipelined(
          n_chunks,
          [&](int64_t c, int nb) {
            if (tid < kKeyChunk) stage_tokens(c * kKeyChunk, nb);
          },
          [&](int nb, int buf) {
            stage_chunk_rows<scalar_t, C, G, W * kWarpSize>(
                sRow[nb], y1, y2, n_heads, sY1 + buf * G * kHeadTile, sY2 + buf * G * kHeadTile);
            cp_async_commit();
          },
          [&](int nb, int buf) {
            consume(rows1(buf), rows2(buf), sCol[nb], sImg[nb], sLse[nb], sD[nb]);
          });
    } else {
      // as the forward: the rows through their own positions, then the tokens, one barrier
      for_each_chunk_plain(
          n_cols,
          [&](int64_t k0) {
            stage_chunk_rows_direct<scalar_t, C, G, W * kWarpSize>(
                k0, n_cols, sBegin, sStart, order, y1, y2, H, h0, n_heads, sY1, sY2);
          },
          [&](int64_t k0) {
            if (tid < kKeyChunk) stage_tokens(k0, 0);
          },
          [&] { consume(rows1(0), rows2(0), sCol[0], sImg[0], sLse[0], sD[0]); });
    }
    if (!active) continue;
    reload_row_tokens(rt, u.w0, gid, order);
    const float scaled[2] = {scale, scale}, ones[2] = {1.0f, 1.0f};
    store_rows<scalar_t, C>(g1, rt, H, h, tig, acc1, scaled);
    if (KV) store_rows<scalar_t, C>(g2, rt, H, h, tig, acc2, ones);
  }
}

template <typename scalar_t, int C, bool KV, int G, int W, bool PIPE>
void launch_pass(const BwdPassArgs& a) {
  const int64_t T = a.x1.size(0), H = a.x1.size(1);
  const dim3 grid(static_cast<unsigned>(a.layout.n_strips + 1),
                  static_cast<unsigned>((H + G - 1) / G));
  const auto kernel = attention_bwd_tiled_kernel<scalar_t, C, KV, G, W, PIPE>;
  const size_t smem = tiled_smem_bytes(C, G) * (PIPE ? 2 : 1);
  static std::atomic<uint64_t> smem_opted{0};
  allow_dynamic_smem(kernel, smem, a.x1.get_device(), smem_opted);
  kernel<<<grid, W * kWarpSize, smem, at::cuda::getCurrentCUDAStream()>>>(
      a.x1.data_ptr<scalar_t>(), a.x2.data_ptr<scalar_t>(), a.y1.data_ptr<scalar_t>(),
      a.y2.data_ptr<scalar_t>(), a.lse.data_ptr<float>(),
      a.o != nullptr ? a.o->data_ptr<scalar_t>() : nullptr, a.delta.data_ptr<float>(),
      a.cell.data_ptr<int64_t>(), a.image_id.data_ptr<int64_t>(), a.order.data_ptr<int64_t>(),
      a.offsets.data_ptr<int64_t>(), T, H, a.g, a.layout.strip, a.layout.strips_per_row,
      a.layout.n_strips, a.exclude_same_image, static_cast<float>(a.scale),
      a.g1.data_ptr<scalar_t>(), a.g2 != nullptr ? a.g2->data_ptr<scalar_t>() : nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// The pass for a's dtype, head dim and heads per block, with W warps per block.
template <int W>
void launch_bwd_tiled_pass_for(const BwdPassArgs& a) {
  dispatch_tiled<kBwdMaxDim>(a.x1.scalar_type(), a.x1.size(2), a.layout,
                             [&](auto tag, auto cc, auto heads) {
    using scalar_t = typename decltype(tag)::type;
    constexpr int C = decltype(cc)::value;
    constexpr int G = decltype(heads)::value;
    // C <= 64 here (kBwdMaxDim): the pipelined passes fit for every G
    if (a.layout.pipe) {
      if (a.kv) return launch_pass<scalar_t, C, true, G, W, true>(a);
      return launch_pass<scalar_t, C, false, G, W, true>(a);
    }
    if (a.kv) {
      launch_pass<scalar_t, C, true, G, W, false>(a);
    } else {
      launch_pass<scalar_t, C, false, G, W, false>(a);
    }
  });
}

}  // namespace
}  // namespace cuda
}  // namespace crossdepth_ops
