// windowed_attention_fwd: fused cross-image windowed attention, forward (docs/spec.md
// section 4).
//
// windowed_attention_fwd_cuda(q, k, v, grid, scale, kernel)
//   q, k, v   (T, H, C) float64 | float32 | float16 | bfloat16, CUDA, one dtype; C <= 256.
//   grid      the grid and window (ops.h GridArgs; docs/spec.md section 3).
//   scale     float: multiplies <q, k>.
//   kernel    kAuto: the tiled kernel (windowed_attention_fwd_tiled.cu) where it is supported
//             and the windows are large (layout.h large_windows), else this file's warp-level
//             kernel; kWarp, kTiled force one (tests, benchmarks).
// Returns
//   out (T, H, C) q.dtype: softmax-weighted sum of the candidates' values; 0 for an invalid
//       query or an empty candidate set.
//   lse (T, H) float32 (float64 for float64 inputs): log-sum-exp of the scaled scores;
//       -inf where out is 0 for that reason.
//
// A group of L lanes per (query, head) (L = 32 / 16 / ... by C, attention.cuh
// dispatch_lanes; lane j holds channels j, j + L, ...). The group walks the query's window
// through group_for_each_candidate, straight from offsets/order: no candidate list, padding,
// gathered K/V or score matrix is ever stored, and the group's lanes fetch window bounds and
// candidate indices side by side, so a candidate costs one dependent read of K and V rather
// than a chain of four. Online softmax in the accumulation type (float32, float64 for
// float64), candidates in canonical order and a fixed-order group reduction: bit-identical
// results run to run.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>

#include <limits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tiled_host.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

// L lanes per (query, head), E channels per lane at most.
template <typename scalar_t, int L, int E>
__global__ void __launch_bounds__(kAttnThreads, kAttnMinBlocks<scalar_t>)
    attention_fwd_kernel(const scalar_t* __restrict__ q, const scalar_t* __restrict__ k,
                         const scalar_t* __restrict__ v, const int64_t* __restrict__ cell,
                         const int64_t* __restrict__ image_id,
                         const int64_t* __restrict__ order,
                         const int64_t* __restrict__ offsets, int64_t T, int64_t H, int64_t C,
                         WindowGeom g, bool exclude_same_image,
                         typename AccType<scalar_t>::type scale, scalar_t* __restrict__ out,
                         typename AccType<scalar_t>::type* __restrict__ lse) {
  using acc_t = typename AccType<scalar_t>::type;
  const int64_t w = (static_cast<int64_t>(blockIdx.x) * kAttnThreads + threadIdx.x) / L;
  if (w >= T * H) return;  // whole groups leave together: their shuffles stay complete
  const LaneGroup<L> grp;
  const int64_t t = div_nonneg(w, H);
  const int64_t h = w - t * H;
  const int64_t row = w * C;  // (t * H + h) * C
  const int64_t c0 = cell[t];

  acc_t qr[E], acc[E];
#pragma unroll
  for (int e = 0; e < E; ++e) {
    const int64_t c = grp.sub + e * L;
    qr[e] = c < C ? static_cast<acc_t>(q[row + c]) : acc_t(0);
    acc[e] = acc_t(0);
  }
  acc_t m = -std::numeric_limits<acc_t>::infinity();
  acc_t l = acc_t(0);
  if (on_grid(c0, g)) {
    // Two candidates per step where the registers hold them: at most 48 bytes of
    // accumulation-type channels per lane.
    constexpr bool kPairs = E * sizeof(acc_t) <= 48;
    group_for_each_candidate_pair<kPairs>(grp, c0, image_id[t], exclude_same_image, g, order, offsets,
                                  image_id, [&](auto count, const int64_t(&cand)[2]) {
      constexpr int N = decltype(count)::value;  // 1 or 2 candidates in this step
      acc_t dot[N], vv[N][E];
#pragma unroll
      for (int i = 0; i < N; ++i) {
        const int64_t krow = (cand[i] * H + h) * C;
        dot[i] = acc_t(0);
#pragma unroll
        for (int e = 0; e < E; ++e) {
          const int64_t c = grp.sub + e * L;
          const bool in = c < C;
          if (in) dot[i] += qr[e] * static_cast<acc_t>(k[krow + c]);
          vv[i][e] = in ? static_cast<acc_t>(v[krow + c]) : acc_t(0);
        }
      }
      acc_t score[N];
      acc_t m_new = m;
#pragma unroll
      for (int i = 0; i < N; ++i) {
        score[i] = grp.sum(dot[i]) * scale;
        m_new = score[i] > m_new ? score[i] : m_new;
      }
      const acc_t corr = exp_acc(m - m_new);  // 0 at the first candidate
      l *= corr;
#pragma unroll
      for (int e = 0; e < E; ++e) acc[e] *= corr;
#pragma unroll
      for (int i = 0; i < N; ++i) {
        const acc_t p = exp_acc(score[i] - m_new);
        l += p;
#pragma unroll
        for (int e = 0; e < E; ++e) acc[e] += p * vv[i][e];
      }
      m = m_new;
    });
  }
  const bool any = l > acc_t(0);
  const acc_t inv_l = any ? acc_t(1) / l : acc_t(0);
#pragma unroll
  for (int e = 0; e < E; ++e) {
    const int64_t c = grp.sub + e * L;
    if (c < C) out[row + c] = static_cast<scalar_t>(acc[e] * inv_l);
  }
  if (grp.sub == 0) lse[w] = any ? m + log_acc(l) : -std::numeric_limits<acc_t>::infinity();
}

template <typename scalar_t, int L, int E>
void launch_fwd(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                const at::Tensor& cell, const at::Tensor& image_id, const at::Tensor& order,
                const at::Tensor& offsets, const WindowGeom& g, bool exclude_same_image,
                double scale, at::Tensor& out, at::Tensor& lse) {
  using acc_t = typename AccType<scalar_t>::type;
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  attention_fwd_kernel<scalar_t, L, E>
      <<<blocks_for(T * H, kAttnThreads / L), kAttnThreads, 0,
         at::cuda::getCurrentCUDAStream()>>>(
          q.data_ptr<scalar_t>(), k.data_ptr<scalar_t>(), v.data_ptr<scalar_t>(),
          cell.data_ptr<int64_t>(), image_id.data_ptr<int64_t>(), order.data_ptr<int64_t>(),
          offsets.data_ptr<int64_t>(), T, H, C, g, exclude_same_image,
          static_cast<acc_t>(scale), out.data_ptr<scalar_t>(), lse.data_ptr<acc_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace

}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_cuda(const at::Tensor& q,
                                                               const at::Tensor& k,
                                                               const at::Tensor& v,
                                                               const GridArgs& grid, double scale,
                                                               cuda::KernelChoice kernel) {
  using namespace cuda;
  const WindowGeom g = make_geom(grid.n_theta, grid.n_h, grid.window, grid.offsets, q.device());
  check_attention_inputs(q, k, v, grid.cell, grid.image_id, grid.order);
  if (tile::use_tiled(kernel, "windowed_attention_fwd", q, grid.window, g.n_cells,
                      tile::kFwdMaxDim, kTiledFwdMinWindowKeys)) {
    return tile::attention_fwd_tiled(q, k, v, grid, g, scale, tile::LayoutOverrides{});
  }
  const bool exclude_same_image = grid.exclude_same_image;
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor qc = q.contiguous(), kc = k.contiguous(), vc = v.contiguous();
  const at::Tensor cells = grid.cell.contiguous(), img = grid.image_id.contiguous();
  const at::Tensor ord = grid.order.contiguous(), offs = grid.offsets.contiguous();
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  const auto lse_dtype = q.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  at::Tensor out = at::empty({T, H, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor lse = at::empty({T, H}, q.options().dtype(lse_dtype));
  if (T * H == 0) return {out, lse};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(),
                                  "windowed_attention_fwd_cuda", [&] {
    dispatch_lanes_best<fwd_lane_channels<scalar_t>(), fwd_lane_channels_wide<scalar_t>()>(
        C, [&](auto lanes, auto e) {
      launch_fwd<scalar_t, decltype(lanes)::value, decltype(e)::value>(
          qc, kc, vc, cells, img, ord, offs, g, exclude_same_image, scale, out, lse);
    });
  });
  return {out, lse};
}

}  // namespace crossdepth_ops
