// windowed_attention_bwd_tiled: the backward of windowed_attention on tensor cores, for large
// windows (docs/spec.md section 4; the contract of windowed_attention_bwd.cu).
//
// windowed_attention_bwd_tiled_cuda(grad_out, q, k, v, out, lse, grid, scale, overrides)
//   grad_out, q, k, v, out (T, H, C) float16 | bfloat16, one dtype, C in {16, 32, 48, 64}.
//   lse (T, H) float32 as returned by the forward; grid, scale and overrides as for the
//   tiled forward (ops.h GridArgs, layout.h LayoutOverrides).
// Returns dq, dk, dv (T, H, C) q.dtype; 0 for invalid tokens and tokens without candidates.
//
// Two launches of one tile kernel, each with one block of W warps per (strip of S cells, group
// of G heads; layout.h tiled_layout for the backward: W = 4, S and G by the tiled forward's
// rule for that W), each warp on one (16-row tile, head) unit, walking the strip's
// window in chunks of 64 tokens staged in shared memory (tokens once for the G heads), like the
// tiled forward (pairs masked by column and camera; a warp skips chunks without a pair):
//   dQ pass:     rows = the strip's tokens as queries, chunk = window tokens as keys (K, V):
//                D_row = rowsum(dO * O) (written for the dK/dV pass, which runs after it),
//                S = Q K^T, dP = dO V^T, P = exp(scale S - lse_row), dS = P (dP - D_row),
//                dQ += dS K.
//   dK/dV pass:  rows = the strip's tokens as KEYS, chunk = window tokens as queries (Q, dO):
//                S' = K Q^T, dP' = V dO^T, P' = exp(scale S' - lse_col), dS' = P' (dP' - D_col),
//                dK += dS' Q, dV += P' dO.
// The candidate relation is symmetric (docs/spec.md section 3), so the window of a key's cell holds
// exactly the queries whose candidate it is, and the column test is the same in both passes
// (0 <= x - i < len1, x the chunk token's strip column, i the row's strip cell). Every output
// row has one writer (the warp holding it), no atomics, fixed chunk order: bit-identical run
// to run. P and dS are rounded to the input dtype before their products, as flash attention
// does. The kernel is in cuda/tiled_bwd.cuh.
//
// windowed_attention_bwd picks it from layout.h kTiledBwdMinWindowKeys (tiled_host.cuh
// use_tiled), or where its `kernel` argument says so.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>

#include <atomic>
#include <cstdint>
#include <limits>
#include <type_traits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tiled_host.cuh"
#include "cuda/tiled_bwd.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd_tiled(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, const WindowGeom& g,
    double scale, const LayoutOverrides& overrides) {
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor go = aligned_contiguous(grad_out), qc = aligned_contiguous(q),
                   kc = aligned_contiguous(k), vc = aligned_contiguous(v);
  const at::Tensor oc = aligned_contiguous(out), lc = lse.contiguous();
  const at::Tensor cells = grid.cell.contiguous(), img = grid.image_id.contiguous(),
                   ord = grid.order.contiguous(), offs = grid.offsets.contiguous();
  const auto opts = q.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor dq = at::empty(q.sizes(), opts);
  at::Tensor dk = at::empty(q.sizes(), opts);
  at::Tensor dv = at::empty(q.sizes(), opts);
  if (q.numel() == 0) return {dq, dk, dv};
  // D, written by the dQ pass for every token (0 off the grid), read by the dK/dV pass.
  at::Tensor delta = at::empty({q.size(0), q.size(1)}, lc.options());
  const TiledLayout layout = tiled_layout(q.size(0), q.size(1), q.size(2), g.n_theta, g.r,
                                          g.n_cells, TiledKernel::kBackward, overrides);
  const bool exclude = grid.exclude_same_image;
  launch_bwd_tiled_pass_for<4>(BwdPassArgs{qc, go, kc, vc, lc, &oc, delta, cells, img, ord,
                                           offs, g, layout, exclude, scale, dq, nullptr, false});
  launch_bwd_tiled_pass_for<4>(BwdPassArgs{kc, vc, qc, go, lc, nullptr, delta, cells, img, ord,
                                           offs, g, layout, exclude, scale, dk, &dv, true});
  return {dq, dk, dv};
}

}  // namespace tile
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_tiled_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, double scale,
    const cuda::tile::LayoutOverrides& overrides) {
  using namespace cuda;
  const WindowGeom g = make_geom(grid.n_theta, grid.n_h, grid.window, grid.offsets, q.device());
  check_attention_inputs(q, k, v, grid.cell, grid.image_id, grid.order);
  check_backward_inputs(grad_out, out, lse, q);
  tile::check_tiled_supported("windowed_attention_bwd_tiled", q, grid.window, g.n_cells,
                              tile::kBwdMaxDim);
  return tile::attention_bwd_tiled(grad_out, q, k, v, out, lse, grid, g, scale, overrides);
}

}  // namespace crossdepth_ops
