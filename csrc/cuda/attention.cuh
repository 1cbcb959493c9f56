// Host helpers shared by windowed_attention_fwd.cu and windowed_attention_bwd.cu.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <type_traits>

#include "cuda/common.cuh"

namespace crossdepth_ops {
namespace cuda {

// Lanes hold up to 8 channels each: C <= 8 * 32.
constexpr int64_t kMaxHeadDim = 8 * kWarpSize;

// Calls fn(std::integral_constant<int, E>) with E, the channels per lane, the smallest of
// 1, 2, 4, 8 with 32 * E >= C.
template <typename Fn>
void dispatch_head_dim(int64_t C, Fn&& fn) {
  if (C <= kWarpSize) {
    fn(std::integral_constant<int, 1>{});
  } else if (C <= 2 * kWarpSize) {
    fn(std::integral_constant<int, 2>{});
  } else if (C <= 4 * kWarpSize) {
    fn(std::integral_constant<int, 4>{});
  } else {
    fn(std::integral_constant<int, 8>{});
  }
}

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
