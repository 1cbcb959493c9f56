// windowed_attention_bwd: fused cross-image windowed attention, backward (docs/spec.md
// section 4).
//
// windowed_attention_bwd_cuda(grad_out, q, k, v, out, lse, grid, scale, kernel)
//   grad_out, q, k, v, out  (T, H, C) one dtype (float64 | float32 | float16 | bfloat16), CUDA.
//   lse       (T, H) float32 (float64 for float64): as returned by the forward.
//   grid, scale, kernel: as for windowed_attention_fwd_cuda (the tiled kernel is
//             windowed_attention_bwd_tiled.cu, from layout.h kTiledBwdMinWindowKeys).
// Returns
//   dq, dk, dv (T, H, C) q.dtype; 0 for invalid tokens and tokens without candidates.
//
// With P_tj = exp(scale <q_t, k_j> - lse_t), dP_tj = <dO_t, v_j> and D_t = <dO_t, O_t>:
//   dq_t = scale * sum_{j in S(t)} P_tj (dP_tj - D_t) k_j
//   dk_j = scale * sum_{t in S(j)} P_tj (dP_tj - D_t) q_t
//   dv_j =         sum_{t in S(j)} P_tj dO_t
// The candidate relation is symmetric (docs/spec.md section 3), so token x gets all three of its
// gradients from ONE walk over its own window (for_each_candidate, the forward's traversal):
// for each candidate y, x is the query of the pair (x, y) for dq_x and the key of the pair
// (y, x) for dk_x and dv_x. One group of L lanes per (token, head) (attention.cuh
// dispatch_lanes, group_for_each_candidate as in the forward) writes its three rows and
// nothing else: no atomics, a fixed summation order, bit-identical results run to run.
// Two launches: D, then the gradients.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tiled_host.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

// D[t, h] = <dO[t, h], O[t, h]> in the accumulation type, L lanes per (token, head).
template <typename scalar_t, int L, int E>
__global__ void __launch_bounds__(kAttnThreads)
    attention_delta_kernel(const scalar_t* __restrict__ grad_out,
                           const scalar_t* __restrict__ out, int64_t TH, int64_t C,
                           typename AccType<scalar_t>::type* __restrict__ delta) {
  using acc_t = typename AccType<scalar_t>::type;
  const int64_t w = (static_cast<int64_t>(blockIdx.x) * kAttnThreads + threadIdx.x) / L;
  if (w >= TH) return;
  const LaneGroup<L> grp;
  acc_t d = acc_t(0);
#pragma unroll
  for (int e = 0; e < E; ++e) {
    const int64_t c = grp.sub + e * L;
    if (c < C) d += static_cast<acc_t>(grad_out[w * C + c]) * static_cast<acc_t>(out[w * C + c]);
  }
  d = grp.sum(d);
  if (grp.sub == 0) delta[w] = d;
}

template <typename scalar_t, int L, int E>
__global__ void __launch_bounds__(kAttnThreads, kAttnMinBlocks<scalar_t>)
    attention_bwd_kernel(const scalar_t* __restrict__ grad_out, const scalar_t* __restrict__ q,
                         const scalar_t* __restrict__ k, const scalar_t* __restrict__ v,
                         const typename AccType<scalar_t>::type* __restrict__ lse,
                         const typename AccType<scalar_t>::type* __restrict__ delta,
                         const int64_t* __restrict__ cell, const int64_t* __restrict__ image_id,
                         const int64_t* __restrict__ order, const int64_t* __restrict__ offsets,
                         int64_t T, int64_t H, int64_t C, WindowGeom g, bool exclude_same_image,
                         typename AccType<scalar_t>::type scale, scalar_t* __restrict__ dq,
                         scalar_t* __restrict__ dk, scalar_t* __restrict__ dv) {
  using acc_t = typename AccType<scalar_t>::type;
  const int64_t w = (static_cast<int64_t>(blockIdx.x) * kAttnThreads + threadIdx.x) / L;
  if (w >= T * H) return;  // whole groups leave together: their shuffles stay complete
  const LaneGroup<L> grp;
  const int64_t x = div_nonneg(w, H);
  const int64_t h = w - x * H;
  const int64_t row = w * C;
  const int64_t c0 = cell[x];

  acc_t qx[E], kx[E], vx[E], dox[E], gq[E], gk[E], gv[E];
#pragma unroll
  for (int e = 0; e < E; ++e) {
    const int64_t c = grp.sub + e * L;
    const bool in = c < C;
    qx[e] = in ? static_cast<acc_t>(q[row + c]) : acc_t(0);
    kx[e] = in ? static_cast<acc_t>(k[row + c]) : acc_t(0);
    vx[e] = in ? static_cast<acc_t>(v[row + c]) : acc_t(0);
    dox[e] = in ? static_cast<acc_t>(grad_out[row + c]) : acc_t(0);
    gq[e] = gk[e] = gv[e] = acc_t(0);
  }
  if (on_grid(c0, g)) {
    const acc_t lse_x = lse[w];
    const acc_t delta_x = delta[w];
    // Two candidates per step where the registers hold them: at most 16 bytes of
    // accumulation-type channels per lane.
    constexpr bool kPairs = E * sizeof(acc_t) <= 16;
    group_for_each_candidate_pair<kPairs>(grp, c0, image_id[x], exclude_same_image, g, order, offsets,
                                  image_id, [&](auto count, const int64_t(&cand)[2]) {
      constexpr int N = decltype(count)::value;  // 1 or 2 candidates in this step
      acc_t qy[N][E], ky[N][E], doy[N][E];
      // Partial dot products of this lane: <q_x,k_y>, <dO_x,v_y>, <q_y,k_x>, <dO_y,v_x>.
      acc_t s_xy[N], dp_xy[N], s_yx[N], dp_yx[N], lse_y[N], delta_y[N];
#pragma unroll
      for (int i = 0; i < N; ++i) {
        const int64_t wy = cand[i] * H + h;
        const int64_t yrow = wy * C;
        lse_y[i] = lse[wy];
        delta_y[i] = delta[wy];
        s_xy[i] = dp_xy[i] = s_yx[i] = dp_yx[i] = acc_t(0);
#pragma unroll
        for (int e = 0; e < E; ++e) {
          const int64_t c = grp.sub + e * L;
          const bool in = c < C;
          qy[i][e] = in ? static_cast<acc_t>(q[yrow + c]) : acc_t(0);
          ky[i][e] = in ? static_cast<acc_t>(k[yrow + c]) : acc_t(0);
          const acc_t vy = in ? static_cast<acc_t>(v[yrow + c]) : acc_t(0);
          doy[i][e] = in ? static_cast<acc_t>(grad_out[yrow + c]) : acc_t(0);
          s_xy[i] += qx[e] * ky[i][e];
          dp_xy[i] += dox[e] * vy;
          s_yx[i] += qy[i][e] * kx[e];
          dp_yx[i] += doy[i][e] * vx[e];
        }
      }
#pragma unroll
      for (int i = 0; i < N; ++i) {
        // x as the query of (x, y); lse_y is finite because x is a candidate of y.
        const acc_t p_xy = exp_acc(grp.sum(s_xy[i]) * scale - lse_x);
        const acc_t p_yx = exp_acc(grp.sum(s_yx[i]) * scale - lse_y[i]);
        const acc_t ds_xy = p_xy * (grp.sum(dp_xy[i]) - delta_x);
        const acc_t ds_yx = p_yx * (grp.sum(dp_yx[i]) - delta_y[i]);
#pragma unroll
        for (int e = 0; e < E; ++e) {
          gq[e] += ds_xy * ky[i][e];
          gk[e] += ds_yx * qy[i][e];
          gv[e] += p_yx * doy[i][e];
        }
      }
    });
  }
#pragma unroll
  for (int e = 0; e < E; ++e) {
    const int64_t c = grp.sub + e * L;
    if (c < C) {
      dq[row + c] = static_cast<scalar_t>(gq[e] * scale);
      dk[row + c] = static_cast<scalar_t>(gk[e] * scale);
      dv[row + c] = static_cast<scalar_t>(gv[e]);
    }
  }
}

template <typename scalar_t, int L, int E>
void launch_bwd(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                const at::Tensor& v, const at::Tensor& out, const at::Tensor& lse,
                const at::Tensor& cell, const at::Tensor& image_id, const at::Tensor& order,
                const at::Tensor& offsets, const WindowGeom& g, bool exclude_same_image,
                double scale, at::Tensor& dq, at::Tensor& dk, at::Tensor& dv) {
  using acc_t = typename AccType<scalar_t>::type;
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  const auto stream = at::cuda::getCurrentCUDAStream();
  const at::Tensor delta = attention_delta(grad_out, out);
  attention_bwd_kernel<scalar_t, L, E>
      <<<blocks_for(T * H, kAttnThreads / L), kAttnThreads, 0, stream>>>(
          grad_out.data_ptr<scalar_t>(), q.data_ptr<scalar_t>(), k.data_ptr<scalar_t>(),
          v.data_ptr<scalar_t>(), lse.data_ptr<acc_t>(), delta.data_ptr<acc_t>(),
          cell.data_ptr<int64_t>(), image_id.data_ptr<int64_t>(), order.data_ptr<int64_t>(),
          offsets.data_ptr<int64_t>(), T, H, C, g, exclude_same_image,
          static_cast<acc_t>(scale), dq.data_ptr<scalar_t>(), dk.data_ptr<scalar_t>(),
          dv.data_ptr<scalar_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace

at::Tensor attention_delta(const at::Tensor& grad_out, const at::Tensor& out) {
  const int64_t T = out.size(0), H = out.size(1), C = out.size(2);
  const auto acc_dtype = out.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  at::Tensor delta = at::empty({T, H}, out.options().dtype(acc_dtype));
  if (T * H == 0) return delta;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, out.scalar_type(),
                                  "attention_delta", [&] {
    using acc_t = typename AccType<scalar_t>::type;
    dispatch_lanes<fwd_lane_channels<scalar_t>()>(C, [&](auto lanes, auto e) {
      constexpr int L = decltype(lanes)::value;
      attention_delta_kernel<scalar_t, L, decltype(e)::value>
          <<<blocks_for(T * H, kAttnThreads / L), kAttnThreads, 0,
             at::cuda::getCurrentCUDAStream()>>>(grad_out.data_ptr<scalar_t>(),
                                                 out.data_ptr<scalar_t>(), T * H, C,
                                                 delta.data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return delta;
}

}  // namespace cuda

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, double scale,
    cuda::KernelChoice kernel) {
  using namespace cuda;
  const WindowGeom g = make_geom(grid.n_theta, grid.n_h, grid.window, grid.offsets, q.device());
  check_attention_inputs(q, k, v, grid.cell, grid.image_id, grid.order);
  check_backward_inputs(grad_out, out, lse, q);
  if (tile::use_tiled(kernel, "windowed_attention_bwd", q, grid.window, g.n_cells,
                      tile::kBwdMaxDim, kTiledBwdMinWindowKeys)) {
    return tile::attention_bwd_tiled(grad_out, q, k, v, out, lse, grid, g, scale,
                                     tile::LayoutOverrides{});
  }
  const bool exclude_same_image = grid.exclude_same_image;
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor go = grad_out.contiguous(), oc = out.contiguous(), lc = lse.contiguous();
  const at::Tensor qc = q.contiguous(), kc = k.contiguous(), vc = v.contiguous();
  const at::Tensor cells = grid.cell.contiguous(), img = grid.image_id.contiguous();
  const at::Tensor ord = grid.order.contiguous(), offs = grid.offsets.contiguous();
  const auto opts = q.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor dq = at::empty(q.sizes(), opts);
  at::Tensor dk = at::empty(q.sizes(), opts);
  at::Tensor dv = at::empty(q.sizes(), opts);
  if (q.numel() == 0) return {dq, dk, dv};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(),
                                  "windowed_attention_bwd_cuda", [&] {
    dispatch_lanes_best<kBwdLaneChannels, kBwdLaneChannelsWide>(q.size(2), [&](auto lanes,
                                                                             auto e) {
      launch_bwd<scalar_t, decltype(lanes)::value, decltype(e)::value>(
          go, qc, kc, vc, oc, lc, cells, img, ord, offs, g, exclude_same_image, scale, dq, dk,
          dv);
    });
  });
  return {dq, dk, dv};
}

}  // namespace crossdepth_ops
