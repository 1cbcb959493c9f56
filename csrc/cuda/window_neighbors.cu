// window_neighbors: explicit CSR candidate lists (docs/spec.md section 3).
//
// window_neighbors_cuda(grid)  (ops.h GridArgs)
//   cell      (T,) int64, CUDA: cell of each token, -1 when invalid (cylinder_bin).
//   image_id  (T,) int64: camera of each token.
//   order     (T,) int64, offsets (n_cells + 1,) int64: the buckets (bucket_sort).
//   n_theta, n_h, window: grid shape and the odd window size K_W.
//   exclude_same_image: drop candidates of the query's own image (the paper's rule).
// Returns
//   nbr_offsets (T + 1,) int64: token t's candidates are nbr_index[nbr_offsets[t] :
//               nbr_offsets[t + 1]]; invalid tokens have none.
//   nbr_index   (nnz,) int64: candidate token indices in canonical order.
//
// Count, exclusive scan, fill; both passes walk the window through for_each_candidate, the
// traversal the attention kernels use. The list size nnz is data-dependent, so this is the
// one op that reads a value back to the host.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>

#include "cuda/common.cuh"
#include "ops.h"

namespace crossdepth_ops {
namespace cuda {
namespace {

constexpr int kThreads = 128;

// One thread per token. With nbr_offsets == nullptr it counts the candidates into
// counts[t]; otherwise it writes them from nbr_index[nbr_offsets[t]] on.
__global__ void neighbors_kernel(const int64_t* __restrict__ cell,
                                 const int64_t* __restrict__ image_id,
                                 const int64_t* __restrict__ order,
                                 const int64_t* __restrict__ offsets, int64_t T, WindowGeom g,
                                 bool exclude_same_image, int64_t* __restrict__ counts,
                                 const int64_t* __restrict__ nbr_offsets,
                                 int64_t* __restrict__ nbr_index) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= T) return;
  const int64_t c = cell[t];
  if (nbr_offsets == nullptr) {
    int64_t n = 0;
    if (on_grid(c, g)) {
      for_each_candidate(c, image_id[t], exclude_same_image, g, order, offsets, image_id,
                         [&](int64_t) { ++n; });
    }
    counts[t] = n;
  } else if (on_grid(c, g)) {
    int64_t pos = nbr_offsets[t];
    for_each_candidate(c, image_id[t], exclude_same_image, g, order, offsets, image_id,
                       [&](int64_t s) { nbr_index[pos++] = s; });
  }
}

}  // namespace
}  // namespace cuda

std::tuple<at::Tensor, at::Tensor> window_neighbors_cuda(const GridArgs& grid) {
  using namespace cuda;
  const at::Tensor& cell = grid.cell;
  const at::Tensor& image_id = grid.image_id;
  const at::Tensor& order = grid.order;
  const bool exclude_same_image = grid.exclude_same_image;
  check_input(cell, "cell", at::kLong, 1);
  check_input(image_id, "image_id", at::kLong, 1, cell.device());
  check_input(order, "order", at::kLong, 1, cell.device());
  const int64_t T = cell.size(0);
  TORCH_CHECK(image_id.size(0) == T && order.size(0) == T,
              "image_id and order must have shape (T,) with T = ", T, ", got ",
              image_id.sizes(), " and ", order.sizes());
  const WindowGeom g = make_geom(grid.n_theta, grid.n_h, grid.window, grid.offsets, cell.device());
  const c10::cuda::CUDAGuard guard(cell.device());
  const auto stream = at::cuda::getCurrentCUDAStream();
  const at::Tensor cells = cell.contiguous();
  const at::Tensor img = image_id.contiguous();
  const at::Tensor ord = order.contiguous();
  const at::Tensor offs = grid.offsets.contiguous();
  at::Tensor counts = at::empty({T}, cells.options());
  at::Tensor nbr_offsets = at::empty({T + 1}, cells.options());
  nbr_offsets.narrow(0, 0, 1).zero_();
  if (T == 0) return {nbr_offsets, at::empty({0}, cells.options())};
  const int64_t blocks = blocks_for(T, kThreads);
  neighbors_kernel<<<blocks, kThreads, 0, stream>>>(
      cells.data_ptr<int64_t>(), img.data_ptr<int64_t>(), ord.data_ptr<int64_t>(),
      offs.data_ptr<int64_t>(), T, g, exclude_same_image, counts.data_ptr<int64_t>(), nullptr,
      nullptr);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  at::Tensor tail = nbr_offsets.narrow(0, 1, T);
  at::cumsum_out(tail, counts, 0);
  // The one host read of the pipeline: the size of the lists.
  const int64_t nnz = nbr_offsets[T].item<int64_t>();
  at::Tensor nbr_index = at::empty({nnz}, cells.options());
  if (nnz > 0) {
    neighbors_kernel<<<blocks, kThreads, 0, stream>>>(
        cells.data_ptr<int64_t>(), img.data_ptr<int64_t>(), ord.data_ptr<int64_t>(),
        offs.data_ptr<int64_t>(), T, g, exclude_same_image, nullptr,
        nbr_offsets.data_ptr<int64_t>(), nbr_index.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {nbr_offsets, nbr_index};
}

}  // namespace crossdepth_ops
