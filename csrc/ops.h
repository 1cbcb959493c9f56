// Host entry points of the CUDA kernels, one per op; each is defined (and documented
// argument by argument) in csrc/cuda/<op>.cu and registered in csrc/register.cpp as
// crossdepth_ops::cuda_<op>. The contract is docs/backends.md; the semantics SPEC.md.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <optional>
#include <tuple>
#include <vector>

namespace crossdepth_ops {

std::tuple<at::Tensor, at::Tensor> cylinder_bin_cuda(const at::Tensor& points,
                                                     const at::Tensor& frame_id,
                                                     const at::Tensor& valid,
                                                     const std::optional<at::Tensor>& h_range,
                                                     int64_t n_frames, int64_t n_theta,
                                                     int64_t n_h);

std::tuple<at::Tensor, at::Tensor, at::Tensor> bucket_sort_cuda(const at::Tensor& cell,
                                                                int64_t n_cells);

std::tuple<at::Tensor, at::Tensor> window_neighbors_cuda(const at::Tensor& cell,
                                                         const at::Tensor& image_id,
                                                         const at::Tensor& order,
                                                         const at::Tensor& offsets,
                                                         int64_t n_theta, int64_t n_h,
                                                         int64_t window,
                                                         bool exclude_same_image);

std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale);

// The tensor-core forward for large windows (csrc/cuda/windowed_attention_fwd_tiled.cu);
// windowed_attention_fwd_cuda calls it by itself where it is supported and the windows are
// large (see there), and it is registered on its own for tests and benchmarks.
std::tuple<at::Tensor, at::Tensor> windowed_attention_fwd_tiled_cuda(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale);

// The launch layout the tiled kernels take for T tokens of H heads of dim C on this grid
// (csrc/cuda/tile.cuh tiled_layout, environment overrides included): {cells per strip S,
// heads per block G, number of strips, warps per block W, 1 where the staging is pipelined
// (cp.async, tiled_pipelined) else 0} of the tiled forward, or with `backward` of the tiled
// backward's passes. For tests and benchmarks; no tensors, no device.
std::vector<int64_t> tiled_layout_cuda(int64_t T, int64_t H, int64_t C, int64_t n_theta,
                                       int64_t n_h, int64_t window, int64_t n_frames,
                                       bool backward);

// The tensor-core backward (csrc/cuda/windowed_attention_bwd_tiled.cu): windowed_attention_bwd_cuda
// calls it from tile::kTiledBwdMinWindowKeys expected keys per window (tile::use_tiled), and it
// is registered on its own.
std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_tiled_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale);

std::tuple<at::Tensor, at::Tensor, at::Tensor> windowed_attention_bwd_cuda(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale);

}  // namespace crossdepth_ops
