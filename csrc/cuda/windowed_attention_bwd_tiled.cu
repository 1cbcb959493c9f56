// windowed_attention_bwd_tiled: the backward of windowed_attention on tensor cores, for large
// windows (SPEC.md section 4; the contract of windowed_attention_bwd.cu).
//
// windowed_attention_bwd_tiled_cuda(grad_out, q, k, v, out, lse, cell, image_id, order,
//                                   offsets, n_theta, n_h, window, exclude_same_image, scale)
//   grad_out, q, k, v, out (T, H, C) float16 | bfloat16, one dtype, C in {16, 32, 48, 64}.
//   lse (T, H) float32 as returned by the forward; the grid and window as for the forward.
// Returns dq, dk, dv (T, H, C) q.dtype; 0 for invalid tokens and tokens without candidates.
//
// Two launches of one tile kernel, each with one block of W warps per (strip of S cells, group
// of G heads; tile::tiled_layout for the backward: W = 4 unless forced, S and G by the tiled
// forward's rule for that W), each warp on one (16-row tile, head) unit, walking the strip's
// window in chunks of 64 tokens staged in shared memory (tokens once for the G heads), like the
// tiled forward (pairs masked by column and camera; a warp skips chunks without a pair):
//   dQ pass:     rows = the strip's tokens as queries, chunk = window tokens as keys (K, V):
//                D_row = rowsum(dO * O) (written for the dK/dV pass, which runs after it),
//                S = Q K^T, dP = dO V^T, P = exp(scale S - lse_row), dS = P (dP - D_row),
//                dQ += dS K.
//   dK/dV pass:  rows = the strip's tokens as KEYS, chunk = window tokens as queries (Q, dO):
//                S' = K Q^T, dP' = V dO^T, P' = exp(scale S' - lse_col), dS' = P' (dP' - D_col),
//                dK += dS' Q, dV += P' dO.
// The candidate relation is symmetric (SPEC.md section 3), so the window of a key's cell holds
// exactly the queries whose candidate it is, and the column test is the same in both passes
// (0 <= x - i < len1, x the chunk token's strip column, i the row's strip cell). Every output
// row has one writer (the warp holding it), no atomics, fixed chunk order: bit-identical run
// to run. P and dS are rounded to the input dtype before their products, as flash attention
// does. The kernel is in cuda/tiled_bwd.cuh (one translation unit per warps per block).
//
// windowed_attention_bwd picks it from tile::kTiledBwdMinWindowKeys (tile::use_tiled);
// CROSSDEPTH_OPS_CUDA_BWD=warp|tiled forces one (see windowed_attention_bwd.cu).
#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>

#include <atomic>
#include <cstdint>
#include <limits>
#include <type_traits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/tile.cuh"
#include "cuda/tiled_bwd.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd_tiled(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    const WindowGeom& g, bool exclude_same_image, double scale) {
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor go = aligned_contiguous(grad_out), qc = aligned_contiguous(q),
                   kc = aligned_contiguous(k), vc = aligned_contiguous(v);
  const at::Tensor oc = aligned_contiguous(out), lc = lse.contiguous();
  const at::Tensor cells = cell.contiguous(), img = image_id.contiguous(),
                   ord = order.contiguous(), offs = offsets.contiguous();
  const auto opts = q.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor dq = at::empty(q.sizes(), opts);
  at::Tensor dk = at::empty(q.sizes(), opts);
  at::Tensor dv = at::empty(q.sizes(), opts);
  if (q.numel() == 0) return {dq, dk, dv};
  // D, written by the dQ pass for every token (0 off the grid), read by the dK/dV pass.
  at::Tensor delta = at::empty({q.size(0), q.size(1)}, lc.options());
  // Sorted space: the chunk side of each pass gathered into bucket order, K and V for the dQ
  // pass, then Q and dO (into the same buffers; the stream orders the reuse) with lse and D
  // for the dK/dV pass.
  const bool sorted = tiled_sorted();
  at::Tensor ys1, ys2, img_s, col_s, lse_s, delta_s, none;
  SortedSide sd_q{nullptr, nullptr, nullptr, nullptr}, sd_kv = sd_q;
  if (sorted) {
    const int64_t T = q.size(0);
    ys1 = at::empty_like(kc);
    ys2 = at::empty_like(vc);
    img_s = at::empty({T}, img.options());
    col_s = at::empty({T}, img.options().dtype(at::kInt));
    lse_s = at::empty_like(lc);
    delta_s = at::empty_like(delta);
    sd_q = SortedSide{img_s.data_ptr<int64_t>(), col_s.data_ptr<int>(), nullptr, nullptr};
    sd_kv = SortedSide{sd_q.img, sd_q.col, lse_s.data_ptr<float>(), delta_s.data_ptr<float>()};
  }
  const TiledLayout layout =
      tiled_layout(q.size(0), q.size(1), q.size(2), g, TiledKernel::kBackward);
  const auto pass = layout.warps == 8 ? launch_bwd_tiled_pass_w8 : launch_bwd_tiled_pass_w4;
  if (sorted) {
    sorted_gather(kc, vc, ord, img, cells, g.n_theta, none, none, ys1, ys2, img_s, col_s, none,
                  none);
  }
  pass(BwdPassArgs{qc, go, sorted ? ys1 : kc, sorted ? ys2 : vc, lc, &oc, delta, cells, img,
                   ord, offs, g, layout, sd_q, exclude_same_image, scale, dq, nullptr, false});
  if (sorted) {
    sorted_gather(qc, go, ord, img, cells, g.n_theta, lc, delta, ys1, ys2, none, none, lse_s,
                  delta_s);
  }
  pass(BwdPassArgs{kc, vc, sorted ? ys1 : qc, sorted ? ys2 : go, lc, nullptr, delta, cells, img,
                   ord, offs, g, layout, sd_kv, exclude_same_image, scale, dk, &dv, true});
  return {dq, dk, dv};
}

void launch_bwd_tiled_pass_w4(const BwdPassArgs& a) { launch_bwd_tiled_pass_for<4>(a); }

}  // namespace tile
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_tiled_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale) {
  using namespace cuda;
  const WindowGeom g = make_geom(n_theta, n_h, window, offsets, q.device());
  check_attention_inputs(q, k, v, cell, image_id, order);
  check_backward_inputs(grad_out, out, lse, q);
  tile::check_tiled_supported("windowed_attention_bwd_tiled", q, window, g.n_cells,
                              tile::kBwdMaxDim);
  return tile::attention_bwd_tiled(grad_out, q, k, v, out, lse, cell, image_id, order,
                                   offsets, g, exclude_same_image, scale);
}

}  // namespace crossdepth_ops
