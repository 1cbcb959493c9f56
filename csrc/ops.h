// Host entry points of the CUDA kernels, one per op; each is defined in csrc/cuda/<op>.cu and
// registered in csrc/register.cpp as crossdepth_ops::cuda_<op>, which builds the arguments
// below from the op's schema. The contract is docs/backends.md; the semantics docs/spec.md.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <optional>
#include <tuple>

#include "cuda/layout.h"

namespace crossdepth_ops {

// The grid and window of window_neighbors and the attention ops (docs/spec.md sections 2-3),
// built once by register.cpp from the op's arguments and passed down unchanged:
//   cell      (T,) int64: cell of each token, -1 when invalid.
//   image_id  (T,) int64: camera of each token.
//   order     (T,) int64: tokens sorted by cell (bucket_sort).
//   offsets   (n_cells + 1,) int64: bucket starts, n_cells = n_frames * n_h * n_theta.
//   n_theta, n_h, window (odd), exclude_same_image: the window.
// The tensors are the caller's (any strides; each kernel takes the contiguous copies it needs)
// and outlive the call.
struct GridArgs {
  const at::Tensor& cell;
  const at::Tensor& image_id;
  const at::Tensor& order;
  const at::Tensor& offsets;
  int64_t n_theta;
  int64_t n_h;
  int64_t window;
  bool exclude_same_image;
};

std::tuple<at::Tensor, at::Tensor> cylinder_bin_cuda(const at::Tensor& points,
                                                     const at::Tensor& frame_id,
                                                     const at::Tensor& valid,
                                                     const std::optional<at::Tensor>& h_range,
                                                     int64_t n_frames, int64_t n_theta,
                                                     int64_t n_h);

std::tuple<at::Tensor, at::Tensor, at::Tensor> bucket_sort_cuda(const at::Tensor& cell,
                                                                int64_t n_cells);

std::tuple<at::Tensor, at::Tensor> window_neighbors_cuda(const GridArgs& grid);

// The forward: the warp-level kernel, or the tiled one where `kernel` says so (kAuto: where it
// is supported and the windows are large, cuda/layout.h large_windows).
std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_cuda(const at::Tensor& q,
                                                               const at::Tensor& k,
                                                               const at::Tensor& v,
                                                               const GridArgs& grid, double scale,
                                                               cuda::KernelChoice kernel);

// The tensor-core forward for large windows (csrc/cuda/windowed_attention_fwd_tiled.cu) in the
// layout of cuda/layout.h tiled_layout with `overrides`.
std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_tiled_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const GridArgs& grid,
    double scale, const cuda::tile::LayoutOverrides& overrides);

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, double scale,
    cuda::KernelChoice kernel);

// The tensor-core backward (csrc/cuda/windowed_attention_bwd_tiled.cu).
std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_tiled_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, double scale,
    const cuda::tile::LayoutOverrides& overrides);

}  // namespace crossdepth_ops
