// Registration of the CUDA kernels as crossdepth_ops::cuda_* operators, and the module init
// that lets `import crossdepth_ops._C` load them.
//
// The schemas are the kernel-function contract of docs/backends.md. The public
// crossdepth_ops::<op> ops (crossdepth_ops/ops/) reach the first five through
// crossdepth_ops/backends/cuda.py when the backend is "cuda". The wrappers below are the one
// place where the schema's flat arguments become the GridArgs, KernelChoice and
// LayoutOverrides that the kernels' host code takes (ops.h, cuda/layout.h).
//
// Explicit kernel configuration (tests, benchmarks), as trailing arguments with defaults:
//   cuda_windowed_attention_fwd / _bwd:  str kernel="auto" | "warp" | "tiled".
//   cuda_windowed_attention_fwd_tiled / _bwd_tiled, cuda_tiled_layout:  int? strip, int? heads,
//     int? warps, bool? pipelined (None: the rule of cuda/layout.h tiled_layout).
#include <Python.h>
#include <torch/library.h>

#include <optional>
#include <string>
#include <vector>

#include "cuda/layout.h"
#include "ops.h"

namespace crossdepth_ops {
namespace {

using cuda::KernelChoice;
using cuda::tile::LayoutOverrides;
using cuda::tile::TiledKernel;

KernelChoice kernel_choice(const std::string& kernel) {
  if (kernel == "auto") return KernelChoice::kAuto;
  if (kernel == "warp") return KernelChoice::kWarp;
  if (kernel == "tiled") return KernelChoice::kTiled;
  TORCH_CHECK(false, "kernel must be \"auto\", \"warp\" or \"tiled\", got \"", kernel, "\"");
}

LayoutOverrides layout_overrides(const std::optional<int64_t>& strip,
                                 const std::optional<int64_t>& heads,
                                 const std::optional<int64_t>& warps,
                                 const std::optional<bool>& pipelined, TiledKernel kernel) {
  // Out-of-range values fail below: a value that does not fit an int is mapped to -1.
  const auto narrow = [](const std::optional<int64_t>& x) {
    return !x ? 0 : (*x >= 1 && *x <= 64 ? static_cast<int>(*x) : -1);
  };
  const LayoutOverrides o{narrow(strip), narrow(heads), narrow(warps),
                          pipelined ? (*pipelined ? 1 : 0) : -1};
  const char* error = cuda::tile::layout_overrides_error(o, kernel);
  TORCH_CHECK(error == nullptr, "tiled layout override: ", error, "; got strip = ",
              strip.value_or(0), ", heads = ", heads.value_or(0), ", warps = ", warps.value_or(0),
              " (0: not given)");
  return o;
}

std::tuple<at::Tensor, at::Tensor> window_neighbors(const at::Tensor& cell,
                                                    const at::Tensor& image_id,
                                                    const at::Tensor& order,
                                                    const at::Tensor& offsets, int64_t n_theta,
                                                    int64_t n_h, int64_t window,
                                                    bool exclude_same_image) {
  return window_neighbors_cuda(
      GridArgs{cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image});
}

std::tuple<at::Tensor, at::Tensor> attention_fwd(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale,
    const std::string& kernel) {
  return windowed_attention_fwd_cuda(
      q, k, v, GridArgs{cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image},
      scale, kernel_choice(kernel));
}

std::tuple<at::Tensor, at::Tensor> attention_fwd_tiled(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale,
    std::optional<int64_t> strip, std::optional<int64_t> heads, std::optional<int64_t> warps,
    std::optional<bool> pipelined) {
  return windowed_attention_fwd_tiled_cuda(
      q, k, v, GridArgs{cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image},
      scale, layout_overrides(strip, heads, warps, pipelined, TiledKernel::kForward));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale,
    const std::string& kernel) {
  return windowed_attention_bwd_cuda(
      grad_out, q, k, v, out, lse,
      GridArgs{cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image}, scale,
      kernel_choice(kernel));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> attention_bwd_tiled(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& cell,
    const at::Tensor& image_id, const at::Tensor& order, const at::Tensor& offsets,
    int64_t n_theta, int64_t n_h, int64_t window, bool exclude_same_image, double scale,
    std::optional<int64_t> strip, std::optional<int64_t> heads, std::optional<int64_t> warps,
    std::optional<bool> pipelined) {
  return windowed_attention_bwd_tiled_cuda(
      grad_out, q, k, v, out, lse,
      GridArgs{cell, image_id, order, offsets, n_theta, n_h, window, exclude_same_image}, scale,
      layout_overrides(strip, heads, warps, pipelined, TiledKernel::kBackward));
}

// The launch layout the tiled kernels take for T tokens of H heads of dim C on this grid
// (cuda/layout.h tiled_layout with the overrides): {cells per strip S, heads per block G,
// number of strips, warps per block W, 1 where the staging is pipelined else 0} of the tiled
// forward, or with `backward` of the tiled backward's passes. Host code only: no tensors, no
// device.
std::vector<int64_t> tiled_layout(int64_t T, int64_t H, int64_t C, int64_t n_theta, int64_t n_h,
                                  int64_t window, int64_t n_frames, bool backward,
                                  std::optional<int64_t> strip, std::optional<int64_t> heads,
                                  std::optional<int64_t> warps,
                                  std::optional<bool> pipelined) {
  TORCH_CHECK(T >= 0 && H >= 1 && C >= 1 && n_theta >= 1 && n_h >= 1 && n_frames >= 1 &&
                  window >= 1 && window % 2 == 1,
              "tiled_layout: expected T >= 0, H, C, n_theta, n_h, n_frames >= 1 and an odd "
              "window >= 1, got T = ", T, ", H = ", H, ", C = ", C, ", n_theta = ", n_theta,
              ", n_h = ", n_h, ", window = ", window, ", n_frames = ", n_frames);
  const TiledKernel kernel = backward ? TiledKernel::kBackward : TiledKernel::kForward;
  const cuda::tile::TiledLayout l =
      cuda::tile::tiled_layout(T, H, C, n_theta, (window - 1) / 2, n_frames * n_h * n_theta,
                               kernel, layout_overrides(strip, heads, warps, pipelined, kernel));
  return {l.strip, l.heads, l.n_strips, l.warps, l.pipe ? 1 : 0};
}

}  // namespace
}  // namespace crossdepth_ops

TORCH_LIBRARY_FRAGMENT(crossdepth_ops, m) {
  m.def(
      "cuda_cylinder_bin(Tensor points, Tensor frame_id, Tensor valid, Tensor? h_range, "
      "int n_frames, int n_theta, int n_h) -> (Tensor, Tensor)");
  m.def("cuda_bucket_sort(Tensor cell, int n_cells) -> (Tensor, Tensor, Tensor)");
  m.def(
      "cuda_window_neighbors(Tensor cell, Tensor image_id, Tensor order, Tensor offsets, "
      "int n_theta, int n_h, int window, bool exclude_same_image) -> (Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_fwd(Tensor q, Tensor k, Tensor v, Tensor cell, "
      "Tensor image_id, Tensor order, Tensor offsets, int n_theta, int n_h, int window, "
      "bool exclude_same_image, float scale, str kernel=\"auto\") -> (Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_fwd_tiled(Tensor q, Tensor k, Tensor v, Tensor cell, "
      "Tensor image_id, Tensor order, Tensor offsets, int n_theta, int n_h, int window, "
      "bool exclude_same_image, float scale, int? strip=None, int? heads=None, "
      "int? warps=None, bool? pipelined=None) -> (Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_bwd(Tensor grad_out, Tensor q, Tensor k, Tensor v, "
      "Tensor out, Tensor lse, Tensor cell, Tensor image_id, Tensor order, Tensor offsets, "
      "int n_theta, int n_h, int window, bool exclude_same_image, float scale, "
      "str kernel=\"auto\") -> (Tensor, Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_bwd_tiled(Tensor grad_out, Tensor q, Tensor k, Tensor v, "
      "Tensor out, Tensor lse, Tensor cell, Tensor image_id, Tensor order, Tensor offsets, "
      "int n_theta, int n_h, int window, bool exclude_same_image, float scale, "
      "int? strip=None, int? heads=None, int? warps=None, bool? pipelined=None) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "cuda_tiled_layout(int T, int H, int C, int n_theta, int n_h, int window, int n_frames, "
      "bool backward=False, int? strip=None, int? heads=None, int? warps=None, "
      "bool? pipelined=None) -> int[]",
      &crossdepth_ops::tiled_layout);
}

TORCH_LIBRARY_IMPL(crossdepth_ops, CUDA, m) {
  m.impl("cuda_cylinder_bin", &crossdepth_ops::cylinder_bin_cuda);
  m.impl("cuda_bucket_sort", &crossdepth_ops::bucket_sort_cuda);
  m.impl("cuda_window_neighbors", &crossdepth_ops::window_neighbors);
  m.impl("cuda_windowed_attention_fwd", &crossdepth_ops::attention_fwd);
  m.impl("cuda_windowed_attention_fwd_tiled", &crossdepth_ops::attention_fwd_tiled);
  m.impl("cuda_windowed_attention_bwd", &crossdepth_ops::attention_bwd);
  m.impl("cuda_windowed_attention_bwd_tiled", &crossdepth_ops::attention_bwd_tiled);
}

// An empty Python module: importing it runs the static registrations above.
extern "C" PyMODINIT_FUNC PyInit__C(void) {
  static PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C",
                                   "crossdepth_ops CUDA kernels (torch.ops.crossdepth_ops.cuda_*)",
                                   -1, nullptr};
  return PyModule_Create(&module_def);
}
