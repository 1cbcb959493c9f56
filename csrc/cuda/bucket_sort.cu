// bucket_sort: a stable sort of the tokens by cell, with the bucket offsets (docs/spec.md
// section 2).
//
// bucket_sort_cuda(cell, n_cells)
//   cell     (T,) int64, CUDA: -1 (invalid) or in [0, n_cells); other values count as -1.
//   n_cells  int: n_frames * n_h * n_theta.
// Returns
//   order          (T,) int64: sorted position -> token index; valid tokens by (cell, token
//                  index), then the invalid ones by token index.
//   offsets        (n_cells + 1,) int64: cell c holds order[offsets[c] : offsets[c + 1]];
//                  offsets[n_cells] is the number of valid tokens.
//   max_occupancy  () int64: the largest cell's token count (the paper's K_max).
//
// Keys are the cells with invalid tokens mapped to n_cells, values the token indices in
// ascending order; CUB's LSD radix sort is stable, so it yields exactly the spec's order, and it
// only sorts the bits that n_cells needs. offsets[c] is the number of sorted keys below c: a
// binary search per cell, which keeps every thread's work at log2(T) whatever the
// occupancy pattern (a change-point scatter would make one thread write all the empty cells
// between two occupied ones). Nothing is read back to the host.
#include <ATen/ATen.h>
#include <ATen/cuda/cub.h>
#include <c10/cuda/CUDAGuard.h>

#include "cuda/common.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

constexpr int kThreads = 256;

__global__ void make_keys_kernel(const int64_t* __restrict__ cell, int64_t T, int64_t n_cells,
                                 int64_t* __restrict__ keys, int64_t* __restrict__ index) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= T) return;
  const int64_t c = cell[t];
  // Off-grid values (the public layer cannot check them on CUDA without a host read) sort
  // with the invalid tokens.
  keys[t] = (c < 0 || c >= n_cells) ? n_cells : c;
  index[t] = t;
}

// Number of entries of the ascending array keys[0:T] that are < c.
__device__ __forceinline__ int64_t lower_bound(const int64_t* __restrict__ keys, int64_t T,
                                               int64_t c) {
  int64_t lo = 0, hi = T;
  while (lo < hi) {
    const int64_t mid = lo + (hi - lo) / 2;
    if (keys[mid] < c) {
      lo = mid + 1;
    } else {
      hi = mid;
    }
  }
  return lo;
}

// One thread per entry of offsets: a binary search for offsets[c]; the occupancy of cell c,
// offsets[c + 1] - offsets[c], takes the next lane's search (the warp's last lane searches
// once more). The maximum is reduced per warp, then one integer atomicMax per warp
// (order-independent, so deterministic).
__global__ void offsets_kernel(const int64_t* __restrict__ sorted_keys, int64_t T,
                               int64_t n_cells, int64_t* __restrict__ offsets,
                               unsigned long long* __restrict__ max_occupancy) {
  const int64_t c = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  const int lane = static_cast<int>(threadIdx.x % kWarpSize);
  const int64_t begin = c <= n_cells ? lower_bound(sorted_keys, T, c) : T;
  if (c <= n_cells) offsets[c] = begin;
  int64_t next = __shfl_down_sync(0xffffffffu, begin, 1);
  if (lane == kWarpSize - 1 && c < n_cells) next = lower_bound(sorted_keys, T, c + 1);
  using u64 = unsigned long long;
  const u64 occupancy = warp_reduce(c < n_cells ? static_cast<u64>(next - begin) : u64{0},
                                    [](u64 x, u64 y) { return y > x ? y : x; });
  if (lane == 0 && occupancy > 0) atomicMax(max_occupancy, occupancy);
}

}  // namespace
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor, at::Tensor> bucket_sort_cuda(const at::Tensor& cell,
                                                                int64_t n_cells) {
  using namespace cuda;
  check_input(cell, "cell", at::kLong, 1);
  TORCH_CHECK(n_cells >= 1, "n_cells must be >= 1, got ", n_cells);
  const c10::cuda::CUDAGuard guard(cell.device());
  const auto stream = at::cuda::getCurrentCUDAStream();
  const at::Tensor cells = cell.contiguous();
  const int64_t T = cells.size(0);
  TORCH_CHECK(T <= std::numeric_limits<int>::max(), "bucket_sort supports at most 2^31 - 1 "
              "tokens (CUB's sort), got ", T);
  const auto long_opts = cells.options();
  at::Tensor order = at::empty({T}, long_opts);
  at::Tensor offsets = at::empty({n_cells + 1}, long_opts);
  at::Tensor max_occupancy = at::zeros({}, long_opts);
  at::Tensor sorted_keys = at::empty({T}, long_opts);
  if (T > 0) {
    at::Tensor keys = at::empty({T}, long_opts);
    at::Tensor index = at::empty({T}, long_opts);
    make_keys_kernel<<<blocks_for(T, kThreads), kThreads, 0, stream>>>(
        cells.data_ptr<int64_t>(), T, n_cells, keys.data_ptr<int64_t>(),
        index.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    const int end_bit = at::cuda::cub::get_num_bits(static_cast<uint64_t>(n_cells));
    at::cuda::cub::radix_sort_pairs<int64_t, int64_t>(
        keys.data_ptr<int64_t>(), sorted_keys.data_ptr<int64_t>(), index.data_ptr<int64_t>(),
        order.data_ptr<int64_t>(), T, /*descending=*/false, /*begin_bit=*/0, end_bit);
  }
  offsets_kernel<<<blocks_for(n_cells + 1, kThreads), kThreads, 0, stream>>>(
      sorted_keys.data_ptr<int64_t>(), T, n_cells, offsets.data_ptr<int64_t>(),
      reinterpret_cast<unsigned long long*>(max_occupancy.data_ptr<int64_t>()));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {order, offsets, max_occupancy};
}

}  // namespace crossdepth_ops
