// cylinder_bin: tokens -> cylinder grid cells (docs/spec.md section 1).
//
// cylinder_bin_cuda(points, frame_id, valid, h_range, n_frames, n_theta, n_h)
//   points    (T, 3) float32 | float64, CUDA: token positions in the rig frame (x, y, z).
//   frame_id  (T,) int64: frame of each token, 0 <= frame_id < n_frames (a token with any
//             other frame_id is invalid: the public layer cannot check it without a host read).
//   valid     (T,) bool: the caller's mask (NaN/Inf coordinates and rho <= 1e-6 are
//             detected here).
//   h_range   (n_frames, 2) points.dtype or None: fixed (h_min, h_max) per frame; None
//             reduces them over each frame's valid tokens on the device.
//   n_frames, n_theta, n_h: grid shape; n_cells = n_frames * n_h * n_theta.
// Returns
//   cell        (T,) int64: (f * n_h + v) * n_theta + u, or -1 for an invalid token.
//   h_range_out (n_frames, 2) points.dtype: the range used; (0, 0) for a frame without
//               valid tokens; a copy of h_range when one was given.
//
// Arithmetic: the same operations in the same order and precision as the torch reference
// (points' dtype, every step rounded to nearest through the __*_rn intrinsics, so that the
// compiler cannot contract a multiply and an add into an FMA the CPU does not do). Only
// atan2 may differ by an ulp from the host library; docs/spec.md tolerates that at bin edges.
//
// Launches: init + reduce + cells when h_range is None, cells alone otherwise. The per-frame
// min/max use integer atomics on an order-preserving encoding of the floats (reduced in the
// warp first where its tokens share a frame): exact, and independent of the order in which
// the atomics land. Nothing is read back to the host.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>

#include <cmath>

#include "cuda/common.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

constexpr int kThreads = 256;

__device__ __forceinline__ float add_rn(float a, float b) { return __fadd_rn(a, b); }
__device__ __forceinline__ double add_rn(double a, double b) { return __dadd_rn(a, b); }
__device__ __forceinline__ float sub_rn(float a, float b) { return __fsub_rn(a, b); }
__device__ __forceinline__ double sub_rn(double a, double b) { return __dsub_rn(a, b); }
__device__ __forceinline__ float mul_rn(float a, float b) { return __fmul_rn(a, b); }
__device__ __forceinline__ double mul_rn(double a, double b) { return __dmul_rn(a, b); }
__device__ __forceinline__ float div_rn(float a, float b) { return __fdiv_rn(a, b); }
__device__ __forceinline__ double div_rn(double a, double b) { return __ddiv_rn(a, b); }
__device__ __forceinline__ float sqrt_rn(float a) { return __fsqrt_rn(a); }
__device__ __forceinline__ double sqrt_rn(double a) { return __dsqrt_rn(a); }

// Order-preserving map float -> unsigned integer: a < b  <=>  encode(a) < encode(b)
// (negative floats have their bits flipped, positive ones their sign bit set).
__device__ __forceinline__ unsigned long long encode(float x) {
  const unsigned int b = __float_as_uint(x);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}
__device__ __forceinline__ unsigned long long encode(double x) {
  const unsigned long long b = static_cast<unsigned long long>(__double_as_longlong(x));
  return (b & 0x8000000000000000ull) ? ~b : (b | 0x8000000000000000ull);
}
template <typename scalar_t>
__device__ __forceinline__ scalar_t decode(unsigned long long k);
template <>
__device__ __forceinline__ float decode<float>(unsigned long long k) {
  const unsigned int b = static_cast<unsigned int>(k);
  return __uint_as_float((b & 0x80000000u) ? (b & 0x7fffffffu) : ~b);
}
template <>
__device__ __forceinline__ double decode<double>(unsigned long long k) {
  const unsigned long long b = (k & 0x8000000000000000ull) ? (k & 0x7fffffffffffffffull) : ~k;
  return __longlong_as_double(static_cast<long long>(b));
}

// Empty min slot: no encoding of a float reaches it (the float32 keys are 32-bit).
constexpr unsigned long long kEmptyMin = ~0ull;

// theta and h of one token, and whether it is valid (docs/spec.md "Tokens"; frame in range).
template <typename scalar_t>
__device__ __forceinline__ bool project(const scalar_t* __restrict__ p, bool valid, int64_t f,
                                        int64_t n_frames, scalar_t& theta, scalar_t& h) {
  const scalar_t x = p[0], y = p[1], z = p[2];
  const scalar_t rho = sqrt_rn(add_rn(mul_rn(x, x), mul_rn(y, y)));
  theta = atan2(y, x);
  h = div_rn(z, rho);
  return valid && f >= 0 && f < n_frames && isfinite(x) && isfinite(y) && isfinite(z) &&
         rho > static_cast<scalar_t>(1e-6);
}

__global__ void init_range_kernel(unsigned long long* __restrict__ enc, int64_t n_frames) {
  const int64_t f = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (f >= n_frames) return;
  enc[2 * f] = kEmptyMin;
  enc[2 * f + 1] = 0ull;
}

template <typename scalar_t>
__global__ void reduce_range_kernel(const scalar_t* __restrict__ points,
                                    const int64_t* __restrict__ frame_id,
                                    const bool* __restrict__ valid, int64_t T,
                                    int64_t n_frames, unsigned long long* __restrict__ enc) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  // No early return: the whole warp takes part in the reduction below.
  const bool in = t < T;
  const int64_t f = in ? frame_id[t] : -1;
  scalar_t theta, h;
  const bool ok = in && project(points + 3 * t, valid[t], f, n_frames, theta, h);
  // -0 and +0 are one value for min/max: encode +0, so a frame's range never reports -0
  // (the Warp backend does the same).
  unsigned long long lo = ok ? encode(add_rn(h, scalar_t(0))) : kEmptyMin;
  unsigned long long hi = ok ? lo : 0ull;
  // Where the warp's valid tokens share one frame (the usual case: frames are contiguous),
  // reduce in the warp and let one lane publish: 2 atomics per warp on the frame's two
  // words instead of 2 per token (they all hit the same address, so they serialise).
  const unsigned any = __ballot_sync(0xffffffffu, ok);
  if (any == 0u) return;  // no valid token in this warp (uniform)
  const int64_t f0 = __shfl_sync(0xffffffffu, f, __ffs(static_cast<int>(any)) - 1);
  if (__all_sync(0xffffffffu, !ok || f == f0)) {
    using u64 = unsigned long long;
    lo = warp_reduce(lo, [](u64 x, u64 y) { return y < x ? y : x; });
    hi = warp_reduce(hi, [](u64 x, u64 y) { return y > x ? y : x; });
    if (threadIdx.x % kWarpSize == 0) {
      atomicMin(enc + 2 * f0, lo);
      atomicMax(enc + 2 * f0 + 1, hi);
    }
  } else if (ok) {
    atomicMin(enc + 2 * f, lo);
    atomicMax(enc + 2 * f + 1, hi);
  }
}

// One thread per token; threads t < n_frames also publish the range of frame t.
// enc is the encoded (min, max) per frame when the range was reduced here, else nullptr
// and h_range_in holds the caller's range.
template <typename scalar_t>
__global__ void cell_kernel(const scalar_t* __restrict__ points,
                            const int64_t* __restrict__ frame_id,
                            const bool* __restrict__ valid, int64_t T, int64_t n_frames,
                            int64_t n_theta, int64_t n_h, scalar_t pi, scalar_t theta_factor,
                            const unsigned long long* __restrict__ enc,
                            const scalar_t* __restrict__ h_range_in,
                            int64_t* __restrict__ cell, scalar_t* __restrict__ h_range_out) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (enc != nullptr && t < n_frames) {
    const bool empty = enc[2 * t] == kEmptyMin;
    h_range_out[2 * t] = empty ? scalar_t(0) : decode<scalar_t>(enc[2 * t]);
    h_range_out[2 * t + 1] = empty ? scalar_t(0) : decode<scalar_t>(enc[2 * t + 1]);
  }
  if (t >= T) return;
  const int64_t f = frame_id[t];
  scalar_t theta, h;
  if (!project(points + 3 * t, valid[t], f, n_frames, theta, h)) {
    cell[t] = -1;
    return;
  }
  scalar_t h_min, h_max;
  if (enc != nullptr) {
    h_min = decode<scalar_t>(enc[2 * f]);
    h_max = decode<scalar_t>(enc[2 * f + 1]);
  } else {
    h_min = h_range_in[2 * f];
    h_max = h_range_in[2 * f + 1];
  }
  int64_t u = static_cast<int64_t>(floor(mul_rn(add_rn(theta, pi), theta_factor))) % n_theta;
  if (u < 0) u += n_theta;
  const scalar_t span = sub_rn(h_max, h_min);
  int64_t v = 0;
  if (span > static_cast<scalar_t>(1e-12)) {
    const scalar_t fv =
        floor(mul_rn(div_rn(sub_rn(h, h_min), span), static_cast<scalar_t>(n_h)));
    // Clamp in floating point first: a token far outside a given h_range would overflow
    // the integer conversion (a NaN fv, from an infinite span, lands in row 0).
    v = fv >= static_cast<scalar_t>(n_h - 1) ? n_h - 1
                                              : (fv > scalar_t(0) ? static_cast<int64_t>(fv) : 0);
  }
  cell[t] = (f * n_h + v) * n_theta + u;
}

}  // namespace
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> cylinder_bin_cuda(const at::Tensor& points,
                                                     const at::Tensor& frame_id,
                                                     const at::Tensor& valid,
                                                     const std::optional<at::Tensor>& h_range,
                                                     int64_t n_frames, int64_t n_theta,
                                                     int64_t n_h) {
  using namespace cuda;
  TORCH_CHECK(points.is_cuda(), "points must be a CUDA tensor, got device ", points.device());
  TORCH_CHECK(points.scalar_type() == at::kFloat || points.scalar_type() == at::kDouble,
              "points must be float32 or float64, got ", points.scalar_type());
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "points must have shape (T, 3), got ",
              points.sizes());
  const int64_t T = points.size(0);
  check_input(frame_id, "frame_id", at::kLong, 1, points.device());
  check_input(valid, "valid", at::kBool, 1, points.device());
  TORCH_CHECK(frame_id.size(0) == T && valid.size(0) == T,
              "frame_id and valid must have shape (T,) with T = ", T, ", got ",
              frame_id.sizes(), " and ", valid.sizes());
  TORCH_CHECK(n_frames >= 1 && n_theta >= 1 && n_h >= 1,
              "n_frames, n_theta and n_h must be >= 1, got ", n_frames, ", ", n_theta, ", ",
              n_h);
  if (h_range.has_value()) {
    check_input(*h_range, "h_range", points.scalar_type(), 2, points.device());
    TORCH_CHECK(h_range->size(0) == n_frames && h_range->size(1) == 2,
                "h_range must have shape (n_frames, 2) = (", n_frames, ", 2), got ",
                h_range->sizes());
  }
  const c10::cuda::CUDAGuard guard(points.device());
  const auto stream = at::cuda::getCurrentCUDAStream();
  const at::Tensor pts = points.contiguous();
  const at::Tensor fid = frame_id.contiguous();
  const at::Tensor val = valid.contiguous();
  at::Tensor cell = at::empty({T}, points.options().dtype(at::kLong));
  at::Tensor h_range_out;
  at::Tensor h_in;
  at::Tensor enc;
  if (h_range.has_value()) {
    h_in = h_range->contiguous();
    // A copy, not the caller's tensor: an op's outputs must not alias its inputs.
    h_range_out = h_in.clone();
  } else {
    h_range_out = at::empty({n_frames, 2}, points.options());
    // uint64 encodings held in int64 storage.
    enc = at::empty({n_frames, 2}, points.options().dtype(at::kLong));
    init_range_kernel<<<blocks_for(n_frames, kThreads), kThreads, 0, stream>>>(
        reinterpret_cast<unsigned long long*>(enc.data_ptr<int64_t>()), n_frames);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  const int64_t n_threads = T > n_frames ? T : n_frames;
  // PI and n_theta / (2 PI) are formed in double and rounded once to the points' dtype,
  // as the reference's Python floats are when they meet a tensor.
  const double theta_factor = static_cast<double>(n_theta) / (2.0 * M_PI);
  AT_DISPATCH_FLOATING_TYPES(pts.scalar_type(), "cylinder_bin_cuda", [&] {
    auto* enc_ptr =
        enc.defined() ? reinterpret_cast<unsigned long long*>(enc.data_ptr<int64_t>()) : nullptr;
    if (enc_ptr != nullptr && T > 0) {
      reduce_range_kernel<scalar_t><<<blocks_for(T, kThreads), kThreads, 0, stream>>>(
          pts.data_ptr<scalar_t>(), fid.data_ptr<int64_t>(), val.data_ptr<bool>(), T, n_frames,
          enc_ptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (T > 0 || enc_ptr != nullptr) {
      cell_kernel<scalar_t><<<blocks_for(n_threads, kThreads), kThreads, 0, stream>>>(
          pts.data_ptr<scalar_t>(), fid.data_ptr<int64_t>(), val.data_ptr<bool>(), T,
          n_frames, n_theta, n_h, static_cast<scalar_t>(M_PI),
          static_cast<scalar_t>(theta_factor), enc_ptr,
          h_in.defined() ? h_in.data_ptr<scalar_t>() : nullptr, cell.data_ptr<int64_t>(),
          h_range_out.data_ptr<scalar_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {cell, h_range_out};
}

}  // namespace crossdepth_ops
