// Host side of the tiled kernels (ATen): the dtype / head dim / heads-per-block dispatch, the
// check that the device runs sm_80+ code, the kernel choice of the auto entries, the explicit
// layout overrides, and the entry points of windowed_attention_{fwd,bwd}_tiled.cu. The layout
// itself is layout.h (plain C++).
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>

#include <atomic>
#include <cstdint>
#include <tuple>
#include <type_traits>

#include "cuda/common.cuh"
#include "cuda/layout.h"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

template <typename T>
struct TypeTag {
  using type = T;
};

// Calls fn(TypeTag<c10::Half>) or fn(TypeTag<c10::BFloat16>) for q's dtype (checked before).
template <typename Fn>
void dispatch_half_types(at::ScalarType dtype, Fn&& fn) {
  if (dtype == at::kHalf) {
    fn(TypeTag<c10::Half>{});
  } else {
    fn(TypeTag<c10::BFloat16>{});
  }
}

// Calls fn(std::integral_constant<int, C>) for the head dims the tiled kernels are built for,
// 16, 32, 48, 64 and, when MaxC >= 128, 96 and 128.
template <int MaxC, typename Fn>
void dispatch_tile_dim(int64_t C, Fn&& fn) {
  switch (C) {
    case 16: return fn(std::integral_constant<int, 16>{});
    case 32: return fn(std::integral_constant<int, 32>{});
    case 48: return fn(std::integral_constant<int, 48>{});
    case 64: return fn(std::integral_constant<int, 64>{});
    default: break;
  }
  if constexpr (MaxC >= 128) {
    if (C == 96) return fn(std::integral_constant<int, 96>{});
    if (C == 128) return fn(std::integral_constant<int, 128>{});
  }
  TORCH_CHECK(false, "tiled attention kernel: unsupported head dim ", C);
}

// An empty kernel: its attributes tell which code the driver loaded for the current device.
// A build without sm_80+ code (e.g. TORCH_CUDA_ARCH_LIST="7.5+PTX") JIT-compiles compute_75
// PTX on an sm_80 card, where mma_16816 is __trap(): the tiled kernels must not run then.
namespace {
__global__ void tiled_arch_probe() {}
}  // namespace

// Whether the code loaded for `device` was compiled for compute capability >= 8.0 (cached).
inline bool mma_code_loaded(int device) {
  constexpr int kMaxDevices = 64;
  static std::atomic<int> cached[kMaxDevices] = {};  // 0 unknown, 1 yes, 2 no
  if (device < 0 || device >= kMaxDevices) return false;
  int state = cached[device].load(std::memory_order_relaxed);
  if (state == 0) {
    const c10::cuda::CUDAGuard guard(static_cast<c10::DeviceIndex>(device));
    cudaFuncAttributes attr{};
    const bool ok = cudaFuncGetAttributes(&attr, tiled_arch_probe) == cudaSuccess &&
                    attr.ptxVersion >= 80;
    (void)cudaGetLastError();  // a failed query must not leave a sticky error behind
    state = ok ? 1 : 2;
    cached[device].store(state, std::memory_order_relaxed);
  }
  return state == 1;
}

// Whether a tiled kernel built for head dims up to max_dim (see dispatch_tile_dim) handles q
// (float16/bfloat16, its head dim), this window (<= 31: kMaxRanges), this grid's launch
// (n_cells + 1 blocks by H) and q's device (compute capability >= 8.0, mma.sync bf16).
inline bool tiled_supported(const at::Tensor& q, int64_t window, int64_t n_cells,
                            int64_t max_dim) {
  const auto dt = q.scalar_type();
  const int64_t C = q.size(2);
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const bool dim_ok = C == 16 || C == 32 || C == 48 || C == 64 ||
                      (max_dim >= 128 && (C == 96 || C == 128));
  if (!dim_ok || window > 31) return false;
  if (n_cells >= (int64_t{1} << 31) - 1 || q.size(1) > 65535) return false;
  return at::cuda::getDeviceProperties(q.get_device())->major >= 8 &&
         mma_code_loaded(q.get_device());
}

// Lets `kernel` launch with `bytes` of dynamic shared memory: where its static and dynamic
// shared memory together pass the default 48 KB a kernel must opt in, once per device
// (`done`: a bit per device, one variable per kernel; devices past 63 opt in on every call).
// It opts in whatever `bytes` is, since its static arrays count against the same 48 KB (a
// pipelined forward with 4 heads forced at C = 16 takes exactly 48 KB of dynamic memory
// besides 4 KB of static arrays: refused at launch as an invalid argument without it).
template <typename Kernel>
inline void allow_dynamic_smem(Kernel kernel, size_t bytes, int device,
                               std::atomic<uint64_t>& done) {
  if (bytes == 0) return;
  const uint64_t bit = device >= 0 && device < 64 ? uint64_t{1} << device : 0;
  if (bit != 0 && (done.load(std::memory_order_relaxed) & bit) != 0) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(bytes)));
  done.fetch_or(bit, std::memory_order_relaxed);
}

// Calls fn(std::integral_constant<int, G>) for the layout's heads per block G.
template <typename Fn>
void dispatch_tile_heads(const TiledLayout& layout, Fn&& fn) {
  switch (layout.heads) {
    case 4: return fn(std::integral_constant<int, 4>{});
    case 2: return fn(std::integral_constant<int, 2>{});
    default: return fn(std::integral_constant<int, 1>{});
  }
}

// Calls fn(TypeTag<scalar_t>, std::integral_constant<int, C>, std::integral_constant<int, G>)
// for dtype (float16 | bfloat16), the head dim C (dispatch_tile_dim<MaxC>) and the layout's
// heads per block G: the dispatch of every tiled launch.
template <int MaxC, typename Fn>
void dispatch_tiled(at::ScalarType dtype, int64_t C, const TiledLayout& layout, Fn&& fn) {
  dispatch_half_types(dtype, [&](auto tag) {
    dispatch_tile_dim<MaxC>(C, [&](auto cc) {
      dispatch_tile_heads(layout, [&](auto heads) { fn(tag, cc, heads); });
    });
  });
}

// The raw tiled ops' error where tiled_supported says no.
inline void check_tiled_supported(const char* op, const at::Tensor& q, int64_t window,
                                  int64_t n_cells, int64_t max_dim) {
  TORCH_CHECK(tiled_supported(q, window, n_cells, max_dim), op,
              ": needs float16/bfloat16 q, k, v, C in {16, 32, 48, 64",
              max_dim >= 128 ? ", 96, 128" : "",
              "}, window <= 31, fewer than 2^31 - 1 cells, at most 65535 heads and sm_80+ code "
              "on a GPU of compute capability >= 8.0; got dtype ",
              q.scalar_type(), ", C = ", q.size(2), ", window = ", window);
}

// A 16-byte aligned contiguous copy (the kernels read rows as 16-byte vectors).
inline at::Tensor aligned_contiguous(const at::Tensor& t) {
  at::Tensor c = t.contiguous();
  if (reinterpret_cast<uintptr_t>(c.data_ptr()) % 16 != 0) c = c.clone();
  return c;
}

// Head dims the tiled kernels are built for.
constexpr int64_t kFwdMaxDim = 128;
constexpr int64_t kBwdMaxDim = 64;  // the dK/dV pass holds two accumulators per row

// Whether an attention op with the choice `kernel` runs its tiled kernel: kWarp never, kTiled
// always (an error naming `op` where tiled_supported says no), kAuto where it is supported and
// the windows are large (layout.h large_windows with min_window_keys).
inline bool use_tiled(KernelChoice kernel, const char* op, const at::Tensor& q, int64_t window,
                      int64_t n_cells, int64_t max_dim, int64_t min_window_keys) {
  if (kernel == KernelChoice::kWarp) return false;
  if (kernel == KernelChoice::kTiled) {
    check_tiled_supported(op, q, window, n_cells, max_dim);
    return true;
  }
  return tiled_supported(q, window, n_cells, max_dim) &&
         large_windows(q.size(0), window, n_cells, min_window_keys);
}

// The tiled kernels' entry points on validated inputs (windowed_attention_{fwd,bwd}_cuda and
// the raw *_tiled_cuda ops call these once they have checked the inputs).
std::tuple<at::Tensor, at::Tensor> attention_fwd_tiled(const at::Tensor& q, const at::Tensor& k,
                                                       const at::Tensor& v,
                                                       const GridArgs& grid,
                                                       const WindowGeom& g, double scale,
                                                       const LayoutOverrides& overrides);
std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd_tiled(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const GridArgs& grid, const WindowGeom& g,
    double scale, const LayoutOverrides& overrides);

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
