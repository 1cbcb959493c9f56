// windowed_attention_fwd_tiled: the forward of windowed_attention for large windows, on
// tensor cores (SPEC.md section 4; the same contract as windowed_attention_fwd.cu).
//
// windowed_attention_fwd_tiled_cuda(q, k, v, cell, image_id, order, offsets, n_theta, n_h,
//                                   window, exclude_same_image, scale)
//   q, k, v   (T, H, C) float16 | bfloat16, CUDA, one dtype; C in {16, 32, 48, 64, 96, 128}.
//   cell      (T,) int64: the strips' columns (which strip cell's window holds a key).
//   image_id  (T,) int64; order (T,) int64, offsets (n_cells + 1,) int64: the grid.
//   n_theta, n_h, window (<= 31), exclude_same_image, scale: as in windowed_attention_fwd.
// Returns out (T, H, C) q.dtype and lse (T, H) float32, as windowed_attention_fwd.
//
// Design (docs/backends.md "CUDA kernels"): one block of W warps (4; 8 on request) per (strip
// of S cells of one row, group of G heads), S and G from the mean occupancy
// (tile::tiled_layout). All queries of a strip share one window (the union of their cells'
// windows), so the block walks its ranges of sorted positions (at most 2 per window row) once
// per pass, in chunks of 64 keys: it stages the chunk's tokens once and their K and V rows
// of the G heads in shared memory, and every warp takes one (16-query tile, head) unit (W
// units at a time) and computes the scores of those queries against the
// chunk with mma.sync m16n8k16 (fp32 accumulation), masks per query the keys outside its own
// cell's window (by column) and of its own camera (a warp skips a chunk without a candidate
// for any of its rows), runs the online softmax in registers (exp2 domain) and
// accumulates P V, again on tensor cores (P rounded to the input dtype, as flash attention
// does). Nothing is materialised beyond one chunk of K/V in shared memory. Tokens with an
// invalid cell (sorted past offsets[n_cells]) get out = 0 and lse = -inf from one extra
// block per head group. Fixed chunk order and fixed reductions: bit-identical run to run.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <atomic>
#include <cstdint>
#include <limits>
#include <vector>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/tile.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

using namespace tile;

// Fragment layouts and the building blocks: see cuda/tile.cuh.
template <typename scalar_t, int C, int G, int W>
__global__ void __launch_bounds__(W * kWarpSize, tile_min_blocks(C, W))
    attention_fwd_tiled_kernel(const scalar_t* __restrict__ q, const scalar_t* __restrict__ k,
                               const scalar_t* __restrict__ v,
                               const int64_t* __restrict__ cell,
                               const int64_t* __restrict__ image_id,
                               const int64_t* __restrict__ order,
                               const int64_t* __restrict__ offsets, int64_t T, int64_t H,
                               WindowGeom g, int strip, int64_t strips_per_row,
                               int64_t n_strips, SortedSide sd, bool exclude_same_image,
                               float scale_log2, scalar_t* __restrict__ out,
                               float* __restrict__ lse) {
  static_assert(C % 16 == 0 && C <= 128, "C must be a multiple of 16, at most 128");
  constexpr int NT = C / 8;          // n-tiles of the output
  constexpr int NS = kKeyChunk / 8;  // n-tiles of the scores of one chunk
  constexpr int kHeadTile = kKeyChunk * kLd<C>;  // elements of one head's staged chunk
  constexpr float kNegInf = -std::numeric_limits<float>::infinity();

  // sK[G][kKeyChunk][kLd<C>], then sV likewise (dynamic: G = 4 passes 48 KB at C = 48).
  extern __shared__ __align__(16) unsigned char tiled_smem[];
  scalar_t* const sK = reinterpret_cast<scalar_t*>(tiled_smem);
  scalar_t* const sV = sK + G * kHeadTile;
  __shared__ int64_t sTok[kKeyChunk];
  __shared__ int64_t sImg[kKeyChunk];
  __shared__ int sCol[kKeyChunk];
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
                                               nullptr, lse);
    }
    return;
  }
  const Strip st = strip_of(b, strip, strips_per_row, g);
  const int64_t qb = offsets[st.c0];
  const int64_t qe = offsets[st.c0 + st.n];
  if (qb == qe) return;  // block-uniform: nothing to do for an empty strip

  const WindowRows w = strip_rows(st, g);
  const int len1 = cell_window_len(g);
  if (tid == 0) window_ranges(w, offsets, sBegin, sStart, &sRanges);
  __syncthreads();
  const int64_t n_keys = sStart[sRanges];

  // Work units: (16-query tile, head) pairs (tile_units); every pass stages each chunk's keys
  // once for the block's G heads.
  const int64_t n_units = tile_units(qb, qe, n_heads);
  for (int64_t u0 = 0; u0 < n_units; u0 += W) {
    const TileUnit u = tile_unit(u0, warp, n_units, n_heads, qb);
    const bool active = u.active;  // warp-uniform
    const int64_t h = h0 + u.hh;
    const scalar_t* const sKh = sK + u.hh * kHeadTile;
    const scalar_t* const sVh = sV + u.hh * kHeadTile;
    RowTokens rt = row_tokens(u.w0, qe, active, gid, order, image_id, cell, st.c0);
    uint32_t qa[C / 16][4];
    load_a<scalar_t, C>(q, rt, H, h, tig, qa);
    float o[NT][4];
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) o[nt][e] = 0.0f;
    }
    float m[2] = {kNegInf, kNegInf};
    float l[2] = {0.0f, 0.0f};

    for (int64_t k0 = 0; k0 < n_keys; k0 += kKeyChunk) {
      __syncthreads();  // the previous chunk is consumed
      if (sd.img != nullptr) {  // sorted space (k, v gathered): tokens and rows at once
        if (tid < kKeyChunk) {
          stage_chunk_token_sorted(tid, k0, n_keys, sd, sBegin, sStart, w.a, g.n_theta, sTok,
                                   sImg, sCol);
        }
        stage_chunk_rows_sorted<scalar_t, C, G, W * kWarpSize>(k0, n_keys, sBegin, sStart, k,
                                                               v, H, h0, n_heads, sK, sV);
      } else {
        if (tid < kKeyChunk) {
          stage_chunk_token(tid, k0, n_keys, order, image_id, cell, sBegin, sStart, w.a,
                            g.n_theta, sTok, sImg, sCol);
        }
        __syncthreads();
        stage_chunk_rows<scalar_t, C, G, W * kWarpSize>(sTok, k, v, H, h0, n_heads, sK, sV);
      }
      __syncthreads();
      if (!active) continue;
      // Which of the warp's pairs are candidates (cell window by column, other camera).
      const uint32_t okbits = chunk_mask(rt, sCol, sImg, len1, exclude_same_image, tig);
      if (!__any_sync(0xffffffffu, okbits != 0u)) continue;  // nothing for these 16 rows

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

template <typename scalar_t, int C, int G, int W>
void launch_fwd_tiled(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& cell, const at::Tensor& image_id,
                      const at::Tensor& order, const at::Tensor& offsets, const WindowGeom& g,
                      const TiledLayout& layout, const SortedSide& sd,
                      bool exclude_same_image, double scale, at::Tensor& out,
                      at::Tensor& lse) {
  const int64_t T = q.size(0), H = q.size(1);
  const dim3 grid(static_cast<unsigned>(layout.n_strips + 1),
                  static_cast<unsigned>((H + G - 1) / G));
  const auto kernel = attention_fwd_tiled_kernel<scalar_t, C, G, W>;
  const size_t smem = tiled_smem_bytes<C>(G);
  static std::atomic<uint64_t> smem_opted{0};
  allow_dynamic_smem(kernel, smem, q.get_device(), smem_opted);
  kernel<<<grid, W * kWarpSize, smem, at::cuda::getCurrentCUDAStream()>>>(
      q.data_ptr<scalar_t>(), k.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
      cell.data_ptr<int64_t>(), image_id.data_ptr<int64_t>(), order.data_ptr<int64_t>(),
      offsets.data_ptr<int64_t>(), T, H, g, layout.strip, layout.strips_per_row,
      layout.n_strips, sd, exclude_same_image, static_cast<float>(scale * 1.4426950408889634),  // log2(e)
      out.data_ptr<scalar_t>(), lse.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// One thread per 16-byte vector of a (T, H, C) row: the gathers of tile::sorted_gather.
__global__ void sorted_gather_kernel(const uint4* __restrict__ y1, const uint4* __restrict__ y2,
                                     const int64_t* __restrict__ order,
                                     const int64_t* __restrict__ image_id,
                                     const int64_t* __restrict__ cell, int64_t n_theta,
                                     const float* __restrict__ lse,
                                     const float* __restrict__ delta, int64_t T, int64_t H,
                                     int64_t vpr, uint4* __restrict__ ys1,
                                     uint4* __restrict__ ys2, int64_t* __restrict__ img,
                                     int* __restrict__ col, float* __restrict__ lse_s,
                                     float* __restrict__ delta_s) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= T * vpr) return;
  const int64_t p = div_nonneg(i, vpr);
  const int64_t vec = i - p * vpr;
  const int64_t s = order[p];
  ys1[p * vpr + vec] = y1[s * vpr + vec];
  ys2[p * vpr + vec] = y2[s * vpr + vec];
  if (vec == 0 && img != nullptr) {
    const int64_t c = cell[s];
    img[p] = image_id[s];
    col[p] = c >= 0 ? static_cast<int>(cell_column(c, n_theta)) : 0;
  }
  if (lse_s != nullptr) {
    for (int64_t j = vec; j < H; j += vpr) {
      lse_s[p * H + j] = lse[s * H + j];
      delta_s[p * H + j] = delta[s * H + j];
    }
  }
}

}  // namespace

namespace tile {

void sorted_gather(const at::Tensor& y1, const at::Tensor& y2, const at::Tensor& order,
                   const at::Tensor& image_id, const at::Tensor& cell, int64_t n_theta,
                   const at::Tensor& lse, const at::Tensor& delta, at::Tensor& ys1,
                   at::Tensor& ys2, at::Tensor& img, at::Tensor& col, at::Tensor& lse_s,
                   at::Tensor& delta_s) {
  const int64_t T = y1.size(0), H = y1.size(1);
  const int64_t vpr = y1.size(1) * y1.size(2) * y1.element_size() / 16;
  if (T == 0) return;
  constexpr int kThreads = 256;
  sorted_gather_kernel<<<blocks_for(T * vpr, kThreads), kThreads, 0,
                         at::cuda::getCurrentCUDAStream()>>>(
      reinterpret_cast<const uint4*>(y1.data_ptr()), reinterpret_cast<const uint4*>(y2.data_ptr()),
      order.data_ptr<int64_t>(), image_id.data_ptr<int64_t>(), cell.data_ptr<int64_t>(),
      n_theta, lse.defined() ? lse.data_ptr<float>() : nullptr,
      delta.defined() ? delta.data_ptr<float>() : nullptr, T, H, vpr,
      reinterpret_cast<uint4*>(ys1.data_ptr()), reinterpret_cast<uint4*>(ys2.data_ptr()),
      img.defined() ? img.data_ptr<int64_t>() : nullptr,
      col.defined() ? col.data_ptr<int>() : nullptr,
      lse_s.defined() ? lse_s.data_ptr<float>() : nullptr,
      delta_s.defined() ? delta_s.data_ptr<float>() : nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

std::tuple<at::Tensor, at::Tensor> attention_fwd_tiled(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    const WindowGeom& g, bool exclude_same_image, double scale) {
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor qc = aligned_contiguous(q), kc = aligned_contiguous(k),
                   vc = aligned_contiguous(v);
  const at::Tensor cells = cell.contiguous(), img = image_id.contiguous(),
                   ord = order.contiguous(), offs = offsets.contiguous();
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  at::Tensor out = at::empty({T, H, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor lse = at::empty({T, H}, q.options().dtype(at::kFloat));
  if (T * H == 0) return {out, lse};
  // Sorted space: K and V, cameras and columns in bucket order (freed on return).
  at::Tensor ks = kc, vs = vc, img_s, col_s;
  SortedSide sd{nullptr, nullptr, nullptr, nullptr};
  if (tiled_sorted()) {
    ks = at::empty_like(kc);
    vs = at::empty_like(vc);
    img_s = at::empty({T}, img.options());
    col_s = at::empty({T}, img.options().dtype(at::kInt));
    at::Tensor none;
    sorted_gather(kc, vc, ord, img, cells, g.n_theta, none, none, ks, vs, img_s, col_s, none,
                  none);
    sd.img = img_s.data_ptr<int64_t>();
    sd.col = col_s.data_ptr<int>();
  }
  dispatch_half_types(q.scalar_type(), [&](auto tag) {
    using scalar_t = typename decltype(tag)::type;
    dispatch_tile_dim<kFwdMaxDim>(C, [&](auto cc) {
      constexpr int kC = decltype(cc)::value;
      const TiledLayout layout = tiled_layout(T, H, C, g);
      dispatch_tile_layout(layout, [&](auto heads, auto warps) {
        launch_fwd_tiled<scalar_t, kC, decltype(heads)::value, decltype(warps)::value>(
            qc, ks, vs, cells, img, ord, offs, g, layout, sd, exclude_same_image, scale, out,
            lse);
      });
    });
  });
  return {out, lse};
}

}  // namespace tile
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_tiled_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale) {
  using namespace cuda;
  const WindowGeom g = make_geom(n_theta, n_h, window, offsets, q.device());
  check_attention_inputs(q, k, v, cell, image_id, order);
  tile::check_tiled_supported("windowed_attention_fwd_tiled", q, window, g.n_cells,
                              tile::kFwdMaxDim);
  return tile::attention_fwd_tiled(q, k, v, cell, image_id, order, offsets, g,
                                   exclude_same_image, scale);
}

std::vector<int64_t> tiled_layout_cuda(int64_t T, int64_t H, int64_t C, int64_t n_theta,
                                       int64_t n_h, int64_t window, int64_t n_frames) {
  TORCH_CHECK(T >= 0 && H >= 1 && C >= 1 && n_theta >= 1 && n_h >= 1 && n_frames >= 1 &&
                  window >= 1 && window % 2 == 1,
              "tiled_layout: expected T >= 0, H, C, n_theta, n_h, n_frames >= 1 and an odd "
              "window >= 1, got T = ", T, ", H = ", H, ", C = ", C, ", n_theta = ", n_theta,
              ", n_h = ", n_h, ", window = ", window, ", n_frames = ", n_frames);
  const cuda::WindowGeom g{n_theta, n_h, (window - 1) / 2, n_frames * n_h * n_theta};
  const cuda::tile::TiledLayout l = cuda::tile::tiled_layout(T, H, C, g);
  return {l.strip, l.heads, l.n_strips, l.warps};
}

}  // namespace crossdepth_ops
