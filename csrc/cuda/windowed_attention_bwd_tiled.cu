// windowed_attention_bwd_tiled: the backward of windowed_attention on tensor cores, for large
// windows (SPEC.md section 4; the contract of windowed_attention_bwd.cu).
//
// windowed_attention_bwd_tiled_cuda(grad_out, q, k, v, out, lse, cell, image_id, order,
//                                   offsets, n_theta, n_h, window, exclude_same_image, scale)
//   grad_out, q, k, v, out (T, H, C) float16 | bfloat16, one dtype, C in {16, 32, 48, 64}.
//   lse (T, H) float32 as returned by the forward; the grid and window as for the forward.
// Returns dq, dk, dv (T, H, C) q.dtype; 0 for invalid tokens and tokens without candidates.
//
// Two launches of one tile kernel after D = rowsum(dO * O) (attention_delta), each with one
// block of 4 warps per (cell, head), walking the cell's window in chunks of 64 tokens staged
// in shared memory, like the tiled forward:
//   dQ pass:     rows = the cell's tokens as queries, chunk = window tokens as keys (K, V):
//                S = Q K^T, dP = dO V^T, P = exp(scale S - lse_row), dS = P (dP - D_row),
//                dQ += dS K.
//   dK/dV pass:  rows = the cell's tokens as KEYS, chunk = window tokens as queries (Q, dO):
//                S' = K Q^T, dP' = V dO^T, P' = exp(scale S' - lse_col), dS' = P' (dP' - D_col),
//                dK += dS' Q, dV += P' dO.
// The candidate relation is symmetric (SPEC.md section 3), so the window of a key's cell holds
// exactly the queries whose candidate it is. Every output row has one writer (the warp holding
// it), no atomics, fixed chunk order: bit-identical run to run. P and dS are rounded to the
// input dtype before their products, as flash attention does.
//
// EXPERIMENTAL: compiled but not yet run on a GPU. windowed_attention_bwd uses it only when
// CROSSDEPTH_OPS_CUDA_BWD=tiled (see windowed_attention_bwd.cu).
#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>

#include <cstdint>
#include <limits>
#include <type_traits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/tile.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

using namespace tile;

// KV = false: the dQ pass (x1 = q, x2 = dO for rows; y1 = k, y2 = v staged; row stats).
// KV = true:  the dK/dV pass (x1 = k, x2 = v for rows; y1 = q, y2 = dO staged; column stats).
template <typename scalar_t, int C, bool KV>
__global__ void __launch_bounds__(kTileThreads)
    attention_bwd_tiled_kernel(const scalar_t* __restrict__ x1, const scalar_t* __restrict__ x2,
                               const scalar_t* __restrict__ y1, const scalar_t* __restrict__ y2,
                               const float* __restrict__ lse, const float* __restrict__ delta,
                               const int64_t* __restrict__ image_id,
                               const int64_t* __restrict__ order,
                               const int64_t* __restrict__ offsets, int64_t T, int64_t H,
                               WindowGeom g, bool exclude_same_image, float scale,
                               scalar_t* __restrict__ g1, scalar_t* __restrict__ g2) {
  static_assert(C % 16 == 0 && C <= 64, "C must be a multiple of 16, at most 64");
  constexpr int KS = C / 16;
  constexpr int NT = C / 8;
  constexpr int NS = kKeyChunk / 8;
  constexpr int LD = C + 8;
  constexpr int VPR = C / 8;
  constexpr float kLog2e = 1.4426950408889634f;
  constexpr int64_t kNoImage = std::numeric_limits<int64_t>::min();
  const float scale_log2 = scale * kLog2e;

  __shared__ alignas(16) scalar_t sY1[kKeyChunk * LD];
  __shared__ alignas(16) scalar_t sY2[kKeyChunk * LD];
  __shared__ int64_t sTok[kKeyChunk];
  __shared__ int64_t sImg[kKeyChunk];
  __shared__ float sLse[kKeyChunk];  // KV: lse of the chunk's queries, in the exp2 domain
  __shared__ float sD[kKeyChunk];    // KV: D of the chunk's queries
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

  if (c == g.n_cells) {  // tokens off the grid: zero gradients
    for (int64_t p = offsets[g.n_cells] + tid; p < T; p += kTileThreads) {
      const int64_t row = (order[p] * H + h) * C;
#pragma unroll
      for (int i = 0; i < C; ++i) {
        g1[row + i] = static_cast<scalar_t>(0.0f);
        if (KV) g2[row + i] = static_cast<scalar_t>(0.0f);
      }
    }
    return;
  }
  const int64_t qb = offsets[c];
  const int64_t qe = offsets[c + 1];
  if (qb == qe) return;
  if (tid == 0) window_ranges(c, g, offsets, sBegin, sStart, &sRanges);
  __syncthreads();
  const int64_t n_cols = sStart[sRanges];

  for (int64_t r0 = qb; r0 < qe; r0 += kTileWarps * kRowsPerWarp) {
    const int64_t w0 = r0 + warp * kRowsPerWarp;
    const bool active = w0 < qe;  // warp-uniform
    int64_t tr[2], rimg[2];
    bool rok[2];
    float rlse[2] = {0.0f, 0.0f}, rd[2] = {0.0f, 0.0f};
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      const int64_t p = w0 + gid + 8 * r;
      rok[r] = active && p < qe;
      tr[r] = rok[r] ? order[p] : 0;
      rimg[r] = rok[r] ? image_id[tr[r]] : kNoImage;
      if (!KV && rok[r]) {
        rlse[r] = lse[tr[r] * H + h] * kLog2e;
        rd[r] = delta[tr[r] * H + h];
      }
    }
    uint32_t a1[KS][4], a2[KS][4];
#pragma unroll
    for (int ks = 0; ks < KS; ++ks) {
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = j & 1;
        const int64_t off = (tr[r] * H + h) * C + ks * 16 + (j >> 1) * 8 + 2 * tig;
        a1[ks][j] = rok[r] ? *reinterpret_cast<const uint32_t*>(x1 + off) : 0u;
        a2[ks][j] = rok[r] ? *reinterpret_cast<const uint32_t*>(x2 + off) : 0u;
      }
    }
    float acc1[NT][4], acc2[NT][4];
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
#pragma unroll
      for (int e = 0; e < 4; ++e) acc1[nt][e] = acc2[nt][e] = 0.0f;
    }

    for (int64_t k0 = 0; k0 < n_cols; k0 += kKeyChunk) {
      __syncthreads();
      if (tid < kKeyChunk) {
        const int64_t idx = k0 + tid;
        const int64_t s = idx < n_cols ? order[window_position(idx, sBegin, sStart)] : -1;
        sTok[tid] = s;
        sImg[tid] = s >= 0 ? image_id[s] : kNoImage;
        if (KV) {
          // a finite lse wherever a pair is unmasked (symmetry); 0 keeps masked lanes finite
          const float l = s >= 0 ? lse[s * H + h] : 0.0f;
          sLse[tid] = l == -std::numeric_limits<float>::infinity() ? 0.0f : l * kLog2e;
          sD[tid] = s >= 0 ? delta[s * H + h] : 0.0f;
        }
      }
      __syncthreads();
      for (int i = tid; i < kKeyChunk * VPR; i += kTileThreads) {
        const int key = i / VPR;
        const int vec = i % VPR;
        const int64_t s = sTok[key];
        uint4 u1 = make_uint4(0u, 0u, 0u, 0u), u2 = make_uint4(0u, 0u, 0u, 0u);
        if (s >= 0) {
          const int64_t base = (s * H + h) * C + vec * 8;
          u1 = *reinterpret_cast<const uint4*>(y1 + base);
          u2 = *reinterpret_cast<const uint4*>(y2 + base);
        }
        *reinterpret_cast<uint4*>(sY1 + key * LD + vec * 8) = u1;
        *reinterpret_cast<uint4*>(sY2 + key * LD + vec * 8) = u2;
      }
      __syncthreads();
      if (!active) continue;

      float sc[NS][4], dp[NS][4];
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) sc[nt][e] = dp[nt][e] = 0.0f;
#pragma unroll
        for (int ks = 0; ks < KS; ++ks) {
          const int off = (nt * 8 + gid) * LD + ks * 16 + 2 * tig;
          const uint32_t b1[2] = {*reinterpret_cast<const uint32_t*>(sY1 + off),
                                  *reinterpret_cast<const uint32_t*>(sY1 + off + 8)};
          const uint32_t b2[2] = {*reinterpret_cast<const uint32_t*>(sY2 + off),
                                  *reinterpret_cast<const uint32_t*>(sY2 + off + 8)};
          mma_16816(sc[nt], a1[ks], b1, static_cast<scalar_t*>(nullptr));
          mma_16816(dp[nt], a2[ks], b2, static_cast<scalar_t*>(nullptr));
        }
      }
      // P and dS (sc becomes P, dp becomes dS); masked pairs give exactly 0.
#pragma unroll
      for (int nt = 0; nt < NS; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int r = e >> 1;
          const int key = nt * 8 + 2 * tig + (e & 1);
          const bool ok = rok[r] && sTok[key] >= 0 &&
                          !(exclude_same_image && sImg[key] == rimg[r]);
          const float l2 = KV ? sLse[key] : rlse[r];
          const float d = KV ? sD[key] : rd[r];
          const float p = ok ? exp2f(sc[nt][e] * scale_log2 - l2) : 0.0f;
          sc[nt][e] = p;
          dp[nt][e] = p * (dp[nt][e] - d);
        }
      }
      // acc1 += dS Y1 (dQ += dS K, or dK += dS' Q); KV: acc2 += P Y2 (dV += P' dO).
#pragma unroll
      for (int kk = 0; kk < kKeyChunk / 16; ++kk) {
        const uint32_t ds_a[4] = {
            pack2(dp[2 * kk][0], dp[2 * kk][1], static_cast<scalar_t*>(nullptr)),
            pack2(dp[2 * kk][2], dp[2 * kk][3], static_cast<scalar_t*>(nullptr)),
            pack2(dp[2 * kk + 1][0], dp[2 * kk + 1][1], static_cast<scalar_t*>(nullptr)),
            pack2(dp[2 * kk + 1][2], dp[2 * kk + 1][3], static_cast<scalar_t*>(nullptr))};
        uint32_t p_a[4] = {0u, 0u, 0u, 0u};
        if (KV) {
          p_a[0] = pack2(sc[2 * kk][0], sc[2 * kk][1], static_cast<scalar_t*>(nullptr));
          p_a[1] = pack2(sc[2 * kk][2], sc[2 * kk][3], static_cast<scalar_t*>(nullptr));
          p_a[2] = pack2(sc[2 * kk + 1][0], sc[2 * kk + 1][1], static_cast<scalar_t*>(nullptr));
          p_a[3] = pack2(sc[2 * kk + 1][2], sc[2 * kk + 1][3], static_cast<scalar_t*>(nullptr));
        }
        const int rowoff = (kk * 16 + 2 * tig) * LD + gid;
        const uint16_t* b1r = reinterpret_cast<const uint16_t*>(sY1) + rowoff;
        const uint16_t* b2r = reinterpret_cast<const uint16_t*>(sY2) + rowoff;
#pragma unroll
        for (int nt = 0; nt < NT; ++nt) {
          const uint16_t* bc = b1r + nt * 8;
          const uint32_t b[2] = {pack_bits(bc[0], bc[LD]), pack_bits(bc[8 * LD], bc[9 * LD])};
          mma_16816(acc1[nt], ds_a, b, static_cast<scalar_t*>(nullptr));
          if (KV) {
            const uint16_t* vc = b2r + nt * 8;
            const uint32_t bv[2] = {pack_bits(vc[0], vc[LD]), pack_bits(vc[8 * LD], vc[9 * LD])};
            mma_16816(acc2[nt], p_a, bv, static_cast<scalar_t*>(nullptr));
          }
        }
      }
    }
    if (!active) continue;
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      if (!rok[r]) continue;
      const int64_t row = (tr[r] * H + h) * C;
#pragma unroll
      for (int nt = 0; nt < NT; ++nt) {
        const int64_t col = row + nt * 8 + 2 * tig;
        *reinterpret_cast<uint32_t*>(g1 + col) =
            pack2(acc1[nt][2 * r] * scale, acc1[nt][2 * r + 1] * scale,
                  static_cast<scalar_t*>(nullptr));
        if (KV) {
          *reinterpret_cast<uint32_t*>(g2 + col) =
              pack2(acc2[nt][2 * r], acc2[nt][2 * r + 1], static_cast<scalar_t*>(nullptr));
        }
      }
    }
  }
}

template <typename scalar_t, int C, bool KV>
void launch_pass(const at::Tensor& x1, const at::Tensor& x2, const at::Tensor& y1,
                 const at::Tensor& y2, const at::Tensor& lse, const at::Tensor& delta,
                 const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
                 const WindowGeom& g, bool exclude_same_image, double scale, at::Tensor& g1,
                 at::Tensor* g2) {
  const int64_t T = x1.size(0), H = x1.size(1);
  const dim3 grid(static_cast<unsigned>(g.n_cells + 1), static_cast<unsigned>(H));
  attention_bwd_tiled_kernel<scalar_t, C, KV>
      <<<grid, kTileThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
          x1.data_ptr<scalar_t>(), x2.data_ptr<scalar_t>(), y1.data_ptr<scalar_t>(),
          y2.data_ptr<scalar_t>(), lse.data_ptr<float>(), delta.data_ptr<float>(),
          image_id.data_ptr<int64_t>(), order.data_ptr<int64_t>(), offsets.data_ptr<int64_t>(),
          T, H, g, exclude_same_image, static_cast<float>(scale), g1.data_ptr<scalar_t>(),
          g2 != nullptr ? g2->data_ptr<scalar_t>() : nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename Fn>
void dispatch_bwd_tile_dim(int64_t C, Fn&& fn) {
  switch (C) {
    case 16: fn(std::integral_constant<int, 16>{}); break;
    case 32: fn(std::integral_constant<int, 32>{}); break;
    case 48: fn(std::integral_constant<int, 48>{}); break;
    case 64: fn(std::integral_constant<int, 64>{}); break;
    default: TORCH_CHECK(false, "windowed_attention_bwd_tiled: unsupported head dim ", C);
  }
}

}  // namespace

bool tiled_bwd_supported(const at::Tensor& q, int64_t window) {
  const auto dt = q.scalar_type();
  const int64_t C = q.size(2);
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  if (!(C == 16 || C == 32 || C == 48 || C == 64) || window > 31) return false;
  return at::cuda::getDeviceProperties(q.get_device())->major >= 8;
}

}  // namespace cuda

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_tiled_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale) {
  using namespace cuda;
  const WindowGeom g = make_geom(n_theta, n_h, window, offsets);
  check_attention_inputs(q, k, v, cell, image_id, order);
  TORCH_CHECK(tiled_bwd_supported(q, window),
              "windowed_attention_bwd_tiled: needs float16/bfloat16 q, k, v, C in {16, 32, 48, "
              "64}, window <= 31 and a GPU of compute capability >= 8.0; got dtype ",
              q.scalar_type(), ", C = ", q.size(2), ", window = ", window);
  TORCH_CHECK(grad_out.sizes() == q.sizes() && out.sizes() == q.sizes() &&
                  grad_out.scalar_type() == q.scalar_type() &&
                  out.scalar_type() == q.scalar_type(),
              "grad_out and out must have q's shape and dtype");
  check_input(lse, "lse", at::kFloat, 2);
  TORCH_CHECK(g.n_cells < (int64_t{1} << 31) - 1 && q.size(1) <= 65535,
              "windowed_attention_bwd_tiled: too many cells or heads for the launch grid");
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor go = tile::aligned_contiguous(grad_out), qc = tile::aligned_contiguous(q),
                   kc = tile::aligned_contiguous(k), vc = tile::aligned_contiguous(v);
  const at::Tensor oc = out.contiguous(), lc = lse.contiguous();
  const at::Tensor img = image_id.contiguous(), ord = order.contiguous(),
                   offs = offsets.contiguous();
  const auto opts = q.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor dq = at::empty(q.sizes(), opts);
  at::Tensor dk = at::empty(q.sizes(), opts);
  at::Tensor dv = at::empty(q.sizes(), opts);
  if (q.numel() == 0) return {dq, dk, dv};
  const at::Tensor delta = attention_delta(go, oc);
  const auto launch = [&](auto tag) {
    using scalar_t = typename decltype(tag)::type;
    dispatch_bwd_tile_dim(q.size(2), [&](auto cc) {
      constexpr int C = decltype(cc)::value;
      launch_pass<scalar_t, C, false>(qc, go, kc, vc, lc, delta, img, ord, offs, g,
                                      exclude_same_image, scale, dq, nullptr);
      launch_pass<scalar_t, C, true>(kc, vc, qc, go, lc, delta, img, ord, offs, g,
                                     exclude_same_image, scale, dk, &dv);
    });
  };
  if (q.scalar_type() == at::kHalf) {
    launch(tile::TypeTag<c10::Half>{});
  } else {
    launch(tile::TypeTag<c10::BFloat16>{});
  }
  return {dq, dk, dv};
}

}  // namespace crossdepth_ops
