// windowed_attention_fwd_tiled: the forward of windowed_attention for large windows, on
// tensor cores (SPEC.md section 4; the same contract as windowed_attention_fwd.cu).
//
// windowed_attention_fwd_tiled_cuda(q, k, v, cell, image_id, order, offsets, n_theta, n_h,
//                                   window, exclude_same_image, scale)
//   q, k, v   (T, H, C) float16 | bfloat16, CUDA, one dtype; C in {16, 32, 48, 64, 96, 128}.
//   cell      (T,) int64 (unused beyond the checks: the grid's offsets/order say it all).
//   image_id  (T,) int64; order (T,) int64, offsets (n_cells + 1,) int64: the grid.
//   n_theta, n_h, window (<= 31), exclude_same_image, scale: as in windowed_attention_fwd.
// Returns out (T, H, C) q.dtype and lse (T, H) float32, as windowed_attention_fwd.
//
// Design (docs/backends.md "CUDA kernels"): one block of 4 warps per (cell, head). All
// queries of a cell share their window cells, so the block walks the window's ranges of
// sorted positions (at most 2 per window row) once, in chunks of 64 keys: it stages the
// chunk's K and V rows (head h) in shared memory, and every warp computes the scores of 16
// of the cell's queries against the chunk with mma.sync m16n8k16 (fp32 accumulation), masks
// same-image pairs per query, runs the online softmax in registers (exp2 domain) and
// accumulates P V, again on tensor cores (P rounded to the input dtype, as flash attention
// does). Nothing is materialised beyond one chunk of K/V in shared memory. Tokens with an
// invalid cell (sorted past offsets[n_cells]) get out = 0 and lse = -inf from one extra
// block per head. Fixed chunk order and fixed reductions: bit-identical run to run.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>
#include <limits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/tile.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

using namespace tile;

// Fragment layouts: see cuda/tile.cuh.
template <typename scalar_t, int C>
__global__ void __launch_bounds__(kTileThreads)
    attention_fwd_tiled_kernel(const scalar_t* __restrict__ q, const scalar_t* __restrict__ k,
                               const scalar_t* __restrict__ v,
                               const int64_t* __restrict__ image_id,
                               const int64_t* __restrict__ order,
                               const int64_t* __restrict__ offsets, int64_t T, int64_t H,
                               WindowGeom g, bool exclude_same_image, float scale_log2,
                               scalar_t* __restrict__ out, float* __restrict__ lse) {
  static_assert(C % 16 == 0 && C <= 128, "C must be a multiple of 16, at most 128");
  constexpr int KS = C / 16;        // k-steps of Q K^T
  constexpr int NT = C / 8;         // n-tiles of the output
  constexpr int NS = kKeyChunk / 8; // n-tiles of the scores of one chunk
  constexpr int LD = C + 8;         // shared row stride (elements): conflict-free fragments
  constexpr int VPR = C / 8;        // 16-byte vectors per row
  constexpr float kNegInf = -std::numeric_limits<float>::infinity();
  constexpr int64_t kNoImage = std::numeric_limits<int64_t>::min();

  __shared__ alignas(16) scalar_t sK[kKeyChunk * LD];
  __shared__ alignas(16) scalar_t sV[kKeyChunk * LD];
  __shared__ int64_t sTok[kKeyChunk];
  __shared__ int64_t sImg[kKeyChunk];
  __shared__ int64_t sBegin[kMaxRanges];
  __shared__ int64_t sStart[kMaxRanges + 1];
  __shared__ int sRanges;

  const int64_t c = blockIdx.x;
  const int64_t h = blockIdx.y;
  const int tid = threadIdx.x;
  const int warp = tid / kWarpSize;
  const int lane = tid % kWarpSize;
  const int gid = lane >> 2;
  const int tig = lane & 3;

  if (c == g.n_cells) {  // tokens off the grid: out = 0, lse = -inf
    for (int64_t p = offsets[g.n_cells] + tid; p < T; p += kTileThreads) {
      const int64_t s = order[p];
      scalar_t* o = out + (s * H + h) * C;
#pragma unroll
      for (int i = 0; i < C; ++i) o[i] = static_cast<scalar_t>(0.0f);
      lse[s * H + h] = kNegInf;
    }
    return;
  }
  const int64_t qb = offsets[c];
  const int64_t qe = offsets[c + 1];
  if (qb == qe) return;  // block-uniform: nothing to do for an empty cell

  if (tid == 0) window_ranges(c, g, offsets, sBegin, sStart, &sRanges);
  __syncthreads();
  const int n_ranges = sRanges;
  const int64_t n_keys = sStart[n_ranges];

  for (int64_t q0 = qb; q0 < qe; q0 += kTileWarps * kRowsPerWarp) {
    const int64_t w0 = q0 + warp * kRowsPerWarp;
    const bool active = w0 < qe;  // warp-uniform
    // This thread's two query rows: gid and gid + 8 of the warp's 16.
    int64_t tq[2], qimg[2];
    bool qok[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      const int64_t p = w0 + gid + 8 * r;
      qok[r] = active && p < qe;
      tq[r] = qok[r] ? order[p] : 0;
      qimg[r] = qok[r] ? image_id[tq[r]] : kNoImage;
    }
    uint32_t qa[KS][4];
#pragma unroll
    for (int ks = 0; ks < KS; ++ks) {
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = j & 1;
        const int col = ks * 16 + (j >> 1) * 8 + 2 * tig;
        qa[ks][j] = qok[r] ? *reinterpret_cast<const uint32_t*>(q + (tq[r] * H + h) * C + col)
                           : 0u;
      }
    }
    float o[NT][4];
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) o[nt][e] = 0.0f;
    }
    float m[2] = {kNegInf, kNegInf};
    float l[2] = {0.0f, 0.0f};

    for (int64_t k0 = 0; k0 < n_keys; k0 += kKeyChunk) {
      __syncthreads();  // the previous chunk is consumed (and sStart/sBegin were read)
      if (tid < kKeyChunk) {
        const int64_t idx = k0 + tid;
        int64_t s = -1;
        if (idx < n_keys) s = order[window_position(idx, sBegin, sStart)];
        sTok[tid] = s;
        sImg[tid] = s >= 0 ? image_id[s] : kNoImage;
      }
      __syncthreads();
      for (int i = tid; i < kKeyChunk * VPR; i += kTileThreads) {
        const int key = i / VPR;
        const int vec = i % VPR;
        const int64_t s = sTok[key];
        uint4 kv = make_uint4(0u, 0u, 0u, 0u);
        uint4 vv = make_uint4(0u, 0u, 0u, 0u);
        if (s >= 0) {
          const int64_t base = (s * H + h) * C + vec * 8;
          kv = *reinterpret_cast<const uint4*>(k + base);
          vv = *reinterpret_cast<const uint4*>(v + base);
        }
        *reinterpret_cast<uint4*>(sK + key * LD + vec * 8) = kv;
        *reinterpret_cast<uint4*>(sV + key * LD + vec * 8) = vv;
      }
      __syncthreads();
      if (!active) continue;

      // Scores of the warp's 16 queries against the chunk's 64 keys.
      float sc[NS][4];
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) sc[nt][e] = 0.0f;
#pragma unroll
        for (int ks = 0; ks < KS; ++ks) {
          const scalar_t* kr = sK + (nt * 8 + gid) * LD + ks * 16 + 2 * tig;
          const uint32_t b[2] = {*reinterpret_cast<const uint32_t*>(kr),
                                 *reinterpret_cast<const uint32_t*>(kr + 8)};
          mma_16816(sc[nt], qa[ks], b, static_cast<scalar_t*>(nullptr));
        }
      }
      // Mask (key off the list, same image) and scale into the exp2 domain.
      float mx[2] = {kNegInf, kNegInf};
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int r = e >> 1;
          const int key = nt * 8 + 2 * tig + (e & 1);
          const int64_t kimg = sImg[key];
          const bool ok = qok[r] && sTok[key] >= 0 && !(exclude_same_image && kimg == qimg[r]);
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
      // O += P V: the score tiles 2kk, 2kk+1 are the A fragment of keys 16kk .. 16kk+15.
#pragma unroll
      for (int kk = 0; kk < kKeyChunk / 16; ++kk) {
        const uint32_t pa[4] = {
            pack2(sc[2 * kk][0], sc[2 * kk][1], static_cast<scalar_t*>(nullptr)),
            pack2(sc[2 * kk][2], sc[2 * kk][3], static_cast<scalar_t*>(nullptr)),
            pack2(sc[2 * kk + 1][0], sc[2 * kk + 1][1], static_cast<scalar_t*>(nullptr)),
            pack2(sc[2 * kk + 1][2], sc[2 * kk + 1][3], static_cast<scalar_t*>(nullptr))};
        const uint16_t* vr = reinterpret_cast<const uint16_t*>(sV) + (kk * 16 + 2 * tig) * LD + gid;
#pragma unroll
        for (int nt = 0; nt < NT; ++nt) {
          const uint16_t* vc = vr + nt * 8;
          const uint32_t b[2] = {pack_bits(vc[0], vc[LD]), pack_bits(vc[8 * LD], vc[9 * LD])};
          mma_16816(o[nt], pa, b, static_cast<scalar_t*>(nullptr));
        }
      }
    }
    if (!active) continue;
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      l[r] += __shfl_xor_sync(0xffffffffu, l[r], 1);
      l[r] += __shfl_xor_sync(0xffffffffu, l[r], 2);
    }
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      if (!qok[r]) continue;
      const bool any = l[r] > 0.0f;
      const float inv = any ? 1.0f / l[r] : 0.0f;
      scalar_t* orow = out + (tq[r] * H + h) * C;
#pragma unroll
      for (int nt = 0; nt < NT; ++nt) {
        *reinterpret_cast<uint32_t*>(orow + nt * 8 + 2 * tig) =
            pack2(o[nt][2 * r] * inv, o[nt][2 * r + 1] * inv, static_cast<scalar_t*>(nullptr));
      }
      if (tig == 0) {
        lse[tq[r] * H + h] = any ? (m[r] + log2f(l[r])) * 0.69314718055994531f : kNegInf;
      }
    }
  }
}

template <typename scalar_t, int C>
void launch_fwd_tiled(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& image_id, const at::Tensor& order,
                      const at::Tensor& offsets, const WindowGeom& g, bool exclude_same_image,
                      double scale, at::Tensor& out, at::Tensor& lse) {
  const int64_t T = q.size(0), H = q.size(1);
  const dim3 grid(static_cast<unsigned>(g.n_cells + 1), static_cast<unsigned>(H));
  attention_fwd_tiled_kernel<scalar_t, C><<<grid, kTileThreads, 0,
                                            at::cuda::getCurrentCUDAStream()>>>(
      q.data_ptr<scalar_t>(), k.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
      image_id.data_ptr<int64_t>(), order.data_ptr<int64_t>(), offsets.data_ptr<int64_t>(), T,
      H, g, exclude_same_image, static_cast<float>(scale * 1.4426950408889634), // log2(e)
      out.data_ptr<scalar_t>(), lse.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// Calls fn(std::integral_constant<int, C>) for the head dims the tiled kernel is built for.
template <typename scalar_t, typename Fn>
void dispatch_tile_dim(int64_t C, Fn&& fn) {
  switch (C) {
    case 16: fn(std::integral_constant<int, 16>{}); break;
    case 32: fn(std::integral_constant<int, 32>{}); break;
    case 48: fn(std::integral_constant<int, 48>{}); break;
    case 64: fn(std::integral_constant<int, 64>{}); break;
    case 96: fn(std::integral_constant<int, 96>{}); break;
    case 128: fn(std::integral_constant<int, 128>{}); break;
    default: TORCH_CHECK(false, "windowed_attention_fwd_tiled: unsupported head dim ", C);
  }
}

}  // namespace

bool tiled_fwd_supported(const at::Tensor& q, int64_t window) {
  const auto dt = q.scalar_type();
  const int64_t C = q.size(2);
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  if (!(C == 16 || C == 32 || C == 48 || C == 64 || C == 96 || C == 128) || window > 31) {
    return false;
  }
  const auto* prop = at::cuda::getDeviceProperties(q.get_device());
  return prop->major >= 8;
}

}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_tiled_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale) {
  using namespace cuda;
  const WindowGeom g = make_geom(n_theta, n_h, window, offsets);
  check_attention_inputs(q, k, v, cell, image_id, order);
  TORCH_CHECK(tiled_fwd_supported(q, window),
              "windowed_attention_fwd_tiled: needs float16/bfloat16 q, k, v, C in {16, 32, 48, "
              "64, 96, 128}, window <= 31 and a GPU of compute capability >= 8.0; got dtype ",
              q.scalar_type(), ", C = ", q.size(2), ", window = ", window);
  TORCH_CHECK(g.n_cells < (int64_t{1} << 31) - 1 && q.size(1) <= 65535,
              "windowed_attention_fwd_tiled: too many cells or heads for the launch grid");
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor qc = tile::aligned_contiguous(q), kc = tile::aligned_contiguous(k),
                   vc = tile::aligned_contiguous(v);
  const at::Tensor img = image_id.contiguous(), ord = order.contiguous(),
                   offs = offsets.contiguous();
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  at::Tensor out = at::empty({T, H, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor lse = at::empty({T, H}, q.options().dtype(at::kFloat));
  if (T * H == 0) return {out, lse};
  const auto launch = [&](auto tag) {
    using scalar_t = typename decltype(tag)::type;
    dispatch_tile_dim<scalar_t>(C, [&](auto cc) {
      launch_fwd_tiled<scalar_t, decltype(cc)::value>(qc, kc, vc, img, ord, offs, g,
                                                      exclude_same_image, scale, out, lse);
    });
  };
  if (q.scalar_type() == at::kHalf) {
    launch(tile::TypeTag<c10::Half>{});
  } else {
    launch(tile::TypeTag<c10::BFloat16>{});
  }
  return {out, lse};
}

}  // namespace crossdepth_ops
