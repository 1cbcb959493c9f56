// windowed_attention_fwd_tiled: the forward of windowed_attention for large windows, on
// tensor cores (docs/spec.md section 4; the same contract as windowed_attention_fwd.cu).
//
// windowed_attention_fwd_tiled_cuda(q, k, v, grid, scale, overrides)
//   q, k, v   (T, H, C) float16 | bfloat16, CUDA, one dtype; C in {16, 32, 48, 64, 96, 128}.
//   grid      the grid and window (ops.h GridArgs; window <= 31); the cells give the strips'
//             columns (which strip cell's window holds a key).
//   scale     float: multiplies <q, k>.
//   overrides explicit layout choices (layout.h LayoutOverrides; tests and benchmarks).
// Returns out (T, H, C) q.dtype and lse (T, H) float32, as windowed_attention_fwd.
//
// Design (docs/kernels.md): one block of W warps (8; 4 for strips of one cell) per (strip of S
// cells of one row, group of G heads), S and G from the mean occupancy (layout.h
// tiled_layout). All queries of a strip share one window (the union of their cells'
// windows), so the block walks its ranges of sorted positions (at most 2 per window row) once per
// pass, in chunks of 64 keys: it stages the chunk's tokens once and their K and V rows of the G
// heads in shared memory, and every warp takes one (16-query tile, head) unit (W units at a time)
// and computes the scores of those queries against the chunk with mma.sync m16n8k16 (fp32
// accumulation), masks per query the keys outside its own cell's window (by column) and of its own
// camera (a warp skips a chunk without a candidate for any of its rows), runs the online softmax in
// registers (exp2 domain) and accumulates P V, again on tensor cores (P rounded to the input dtype,
// as flash attention does). Nothing is materialised beyond one chunk of K/V in shared memory.
// Tokens with an invalid cell (sorted past offsets[n_cells]) get out = 0 and lse = -inf from one
// extra block per head group. Fixed chunk order and fixed reductions: bit-identical run to run. The
// kernel is in cuda/tiled_fwd.cuh (one translation unit per warps per block).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <atomic>
#include <cstdint>
#include <limits>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "cuda/tiled_host.cuh"
#include "cuda/tiled_fwd.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

std::tuple<at::Tensor, at::Tensor> attention_fwd_tiled(const at::Tensor& q, const at::Tensor& k,
                                                       const at::Tensor& v,
                                                       const GridArgs& grid,
                                                       const WindowGeom& g, double scale,
                                                       const LayoutOverrides& overrides) {
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor qc = aligned_contiguous(q), kc = aligned_contiguous(k),
                   vc = aligned_contiguous(v);
  const at::Tensor cells = grid.cell.contiguous(), img = grid.image_id.contiguous(),
                   ord = grid.order.contiguous(), offs = grid.offsets.contiguous();
  const int64_t T = q.size(0), H = q.size(1), C = q.size(2);
  at::Tensor out = at::empty({T, H, C}, q.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor lse = at::empty({T, H}, q.options().dtype(at::kFloat));
  if (T * H == 0) return {out, lse};
  const TiledLayout layout =
      tiled_layout(T, H, C, g.n_theta, g.r, g.n_cells, TiledKernel::kForward, overrides);
  const FwdTiledArgs args{qc, kc, vc, cells, img, ord, offs, g, layout,
                          grid.exclude_same_image, scale, out, lse};
  if (layout.warps == 8) {
    launch_fwd_tiled_w8(args);
  } else {
    launch_fwd_tiled_w4(args);
  }
  return {out, lse};
}

void launch_fwd_tiled_w4(const FwdTiledArgs& a) { launch_fwd_tiled_for<4>(a); }

}  // namespace tile
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_tiled_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const GridArgs& grid,
    double scale, const cuda::tile::LayoutOverrides& overrides) {
  using namespace cuda;
  const WindowGeom g = make_geom(grid.n_theta, grid.n_h, grid.window, grid.offsets, q.device());
  check_attention_inputs(q, k, v, grid.cell, grid.image_id, grid.order);
  tile::check_tiled_supported("windowed_attention_fwd_tiled", q, grid.window, g.n_cells,
                              tile::kFwdMaxDim);
  return tile::attention_fwd_tiled(q, k, v, grid, g, scale, overrides);
}

}  // namespace crossdepth_ops
