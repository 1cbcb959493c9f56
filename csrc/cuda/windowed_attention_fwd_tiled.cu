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
// Design (docs/backends.md "CUDA kernels"): one block of W warps (8; 4 for strips of one cell or on
// request) per (strip of S cells of one row, group of G heads), S and G from the mean occupancy
// (tile::tiled_layout). All queries of a strip share one window (the union of their cells'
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
#include <vector>

#include "cuda/attention.cuh"
#include "cuda/common.cuh"
#include "cuda/tile.cuh"
#include "cuda/tiled_fwd.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

using namespace tile;

// One thread per 16-byte vector of a (T, H, C) row: the gathers of tile::sorted_gather.
__global__ void sorted_gather_kernel(const uint4* __restrict__ y1, const uint4* __restrict__ y2,
                                     const int64_t* __restrict__ order,
                                     const int64_t* __restrict__ image_id,
                                     const int64_t* __restrict__ cell, FastDiv theta,
                                     const float* __restrict__ lse,
                                     const float* __restrict__ delta, int64_t T, int64_t H,
                                     FastDiv vpr_div, uint4* __restrict__ ys1,
                                     uint4* __restrict__ ys2, int64_t* __restrict__ img,
                                     int* __restrict__ col, float* __restrict__ lse_s,
                                     float* __restrict__ delta_s) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t vpr = vpr_div.d;
  if (i >= T * vpr) return;
  const int64_t p = div_nonneg(i, vpr_div);
  const int64_t vec = i - p * vpr;
  const int64_t s = order[p];
  ys1[p * vpr + vec] = y1[s * vpr + vec];
  ys2[p * vpr + vec] = y2[s * vpr + vec];
  if (vec == 0 && img != nullptr) {
    const int64_t c = cell[s];
    img[p] = image_id[s];
    col[p] = c >= 0 ? static_cast<int>(cell_column(c, theta)) : 0;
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
      make_fastdiv(n_theta), lse.defined() ? lse.data_ptr<float>() : nullptr,
      delta.defined() ? delta.data_ptr<float>() : nullptr, T, H, make_fastdiv(vpr),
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
  const TiledLayout layout = tiled_layout(T, H, C, g, TiledKernel::kForward);
  const FwdTiledArgs args{qc, ks, vs, cells, img, ord, offs, g, layout, sd, exclude_same_image,
                          scale, out, lse};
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
                                       int64_t n_h, int64_t window, int64_t n_frames,
                                       bool backward) {
  TORCH_CHECK(T >= 0 && H >= 1 && C >= 1 && n_theta >= 1 && n_h >= 1 && n_frames >= 1 &&
                  window >= 1 && window % 2 == 1,
              "tiled_layout: expected T >= 0, H, C, n_theta, n_h, n_frames >= 1 and an odd "
              "window >= 1, got T = ", T, ", H = ", H, ", C = ", C, ", n_theta = ", n_theta,
              ", n_h = ", n_h, ", window = ", window, ", n_frames = ", n_frames);
  const cuda::WindowGeom g{n_theta, n_h, (window - 1) / 2, n_frames * n_h * n_theta};
  const cuda::tile::TiledLayout l = cuda::tile::tiled_layout(
      T, H, C, g,
      backward ? cuda::tile::TiledKernel::kBackward : cuda::tile::TiledKernel::kForward);
  return {l.strip, l.heads, l.n_strips, l.warps, l.pipe ? 1 : 0};
}

}  // namespace crossdepth_ops
