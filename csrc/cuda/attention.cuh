// Host helpers shared by windowed_attention_fwd.cu and windowed_attention_bwd.cu.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <type_traits>

#include "cuda/common.cuh"
#include "cuda/layout.h"

namespace crossdepth_ops {
namespace cuda {

// Lanes hold up to 8 channels each: C <= 8 * 32.
constexpr int64_t kMaxHeadDim = 8 * kWarpSize;

// Lane groups of the warp-level attention kernels: L lanes per (token, head), each holding
// at most E channels. Calls fn(std::integral_constant<int, L>, std::integral_constant<int, E>)
// with L = lanes_for(C, kE) and E = kE, or, where even 32 lanes of kE channels are too few
// (C > 32 * kE), L = 32 and E = 8.
template <int kE, typename Fn>
void dispatch_lanes(int64_t C, Fn&& fn) {
  using std::integral_constant;
  switch (lanes_for(C, kE)) {
    case 1: fn(integral_constant<int, 1>{}, integral_constant<int, kE>{}); break;
    case 2: fn(integral_constant<int, 2>{}, integral_constant<int, kE>{}); break;
    case 4: fn(integral_constant<int, 4>{}, integral_constant<int, kE>{}); break;
    case 8: fn(integral_constant<int, 8>{}, integral_constant<int, kE>{}); break;
    case 16: fn(integral_constant<int, 16>{}, integral_constant<int, kE>{}); break;
    case 32: fn(integral_constant<int, 32>{}, integral_constant<int, kE>{}); break;
    default: fn(integral_constant<int, 32>{}, integral_constant<int, 8>{}); break;
  }
}

// dispatch_lanes<kE2> where layout.h wide_lanes(C, kE, kE2) says so (fewer idle channel
// slots, so fewer window walks a token), else dispatch_lanes<kE>.
template <int kE, int kE2, typename Fn>
void dispatch_lanes_best(int64_t C, Fn&& fn) {
  if (wide_lanes(C, kE, kE2)) {
    dispatch_lanes<kE2>(C, fn);
  } else {
    dispatch_lanes<kE>(C, fn);
  }
}

// Channels per lane at most, the two choices of dispatch_lanes_best: the forward and D hold
// two arrays of them per lane (three with two candidates per step), the backward seven
// (ten), so it takes fewer; float64 halves them (two registers per value).
template <typename scalar_t>
constexpr int fwd_lane_channels() {
  return sizeof(scalar_t) == 8 ? 4 : 8;
}
template <typename scalar_t>
constexpr int fwd_lane_channels_wide() {
  return sizeof(scalar_t) == 8 ? 6 : 12;
}
constexpr int kBwdLaneChannels = 4;
constexpr int kBwdLaneChannelsWide = 6;

// Threads per block of the warp-level attention kernels, and the blocks per SM their
// register budget is set for (2: up to 128 registers; without it ptxas capped them at 64-80
// and spilled, sm_90, nvcc 13.0).
constexpr int kAttnThreads = 256;
template <typename scalar_t>
constexpr int kAttnMinBlocks = sizeof(scalar_t) == 8 ? 1 : 2;  // float64: up to 255 registers

// Second line of validation of the attention inputs (the Python boundary checks first).
inline void check_attention_inputs(const at::Tensor& q, const at::Tensor& k,
                                   const at::Tensor& v, const at::Tensor& cell,
                                   const at::Tensor& image_id,
                                   const at::Tensor& order) {
  TORCH_CHECK(q.is_cuda(), "q must be a CUDA tensor, got device ", q.device());
  TORCH_CHECK(q.dim() == 3, "q must have shape (T, H, C), got ", q.sizes());
  TORCH_CHECK(k.sizes() == q.sizes() && v.sizes() == q.sizes(),
              "k and v must have the shape of q ", q.sizes(), ", got ", k.sizes(), " and ",
              v.sizes());
  TORCH_CHECK(k.device() == q.device() && v.device() == q.device(),
              "k and v must be on q's device ", q.device(), ", got ", k.device(), " and ",
              v.device());
  TORCH_CHECK(k.scalar_type() == q.scalar_type() && v.scalar_type() == q.scalar_type(),
              "q, k and v must have one dtype, got ", q.scalar_type(), ", ", k.scalar_type(),
              ", ", v.scalar_type());
  TORCH_CHECK(q.size(2) >= 1 && q.size(2) <= kMaxHeadDim, "head dim C must be in [1, ",
              kMaxHeadDim, "], got ", q.size(2));
  const int64_t T = q.size(0);
  check_input(cell, "cell", at::kLong, 1, q.device());
  check_input(image_id, "image_id", at::kLong, 1, q.device());
  check_input(order, "order", at::kLong, 1, q.device());
  TORCH_CHECK(cell.size(0) == T && image_id.size(0) == T && order.size(0) == T,
              "cell, image_id and order must have shape (T,) with T = ", T, ", got ",
              cell.sizes(), ", ", image_id.sizes(), ", ", order.sizes());
}

// Second line of validation of the backward's extra inputs (after check_attention_inputs).
inline void check_backward_inputs(const at::Tensor& grad_out, const at::Tensor& out,
                                  const at::Tensor& lse, const at::Tensor& q) {
  TORCH_CHECK(grad_out.sizes() == q.sizes() && out.sizes() == q.sizes(),
              "grad_out and out must have the shape of q ", q.sizes(), ", got ",
              grad_out.sizes(), " and ", out.sizes());
  TORCH_CHECK(grad_out.device() == q.device() && out.device() == q.device(),
              "grad_out and out must be on q's device ", q.device(), ", got ", grad_out.device(),
              " and ", out.device());
  TORCH_CHECK(grad_out.scalar_type() == q.scalar_type() && out.scalar_type() == q.scalar_type(),
              "grad_out and out must have q's dtype ", q.scalar_type(), ", got ",
              grad_out.scalar_type(), " and ", out.scalar_type());
  const auto lse_dtype = q.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  check_input(lse, "lse", lse_dtype, 2, q.device());
  TORCH_CHECK(lse.size(0) == q.size(0) && lse.size(1) == q.size(1),
              "lse must have shape (T, H) = ", q.sizes().slice(0, 2), ", got ", lse.sizes());
}

// D[t, h] = <grad_out[t, h], out[t, h]> ((T, H) float32, float64 for float64), one launch on
// the current stream (windowed_attention_bwd.cu). Both inputs contiguous (T, H, C).
at::Tensor attention_delta(const at::Tensor& grad_out, const at::Tensor& out);

}  // namespace cuda
}  // namespace crossdepth_ops
