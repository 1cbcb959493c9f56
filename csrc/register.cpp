// Registration of the CUDA kernels as crossdepth_ops::cuda_* operators, and the module
// init that lets `import crossdepth_ops._C` load them.
//
// The schemas are the kernel-function contract of docs/backends.md. The public
// crossdepth_ops::<op> custom ops (crossdepth_ops/ops/custom_ops.py) reach these through
// crossdepth_ops/backends/cuda.py when the backend is "cuda".
#include <Python.h>
#include <torch/library.h>

#include "ops.h"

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
      "bool exclude_same_image, float scale) -> (Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_fwd_tiled(Tensor q, Tensor k, Tensor v, Tensor cell, "
      "Tensor image_id, Tensor order, Tensor offsets, int n_theta, int n_h, int window, "
      "bool exclude_same_image, float scale) -> (Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_bwd(Tensor grad_out, Tensor q, Tensor k, Tensor v, "
      "Tensor out, Tensor lse, Tensor cell, Tensor image_id, Tensor order, Tensor offsets, "
      "int n_theta, int n_h, int window, bool exclude_same_image, float scale) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "cuda_windowed_attention_bwd_tiled(Tensor grad_out, Tensor q, Tensor k, Tensor v, "
      "Tensor out, Tensor lse, Tensor cell, Tensor image_id, Tensor order, Tensor offsets, "
      "int n_theta, int n_h, int window, bool exclude_same_image, float scale) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "cuda_tiled_layout(int T, int H, int C, int n_theta, int n_h, int window, int n_frames, "
      "bool backward=False) -> int[]",
      &crossdepth_ops::tiled_layout_cuda);
}

TORCH_LIBRARY_IMPL(crossdepth_ops, CUDA, m) {
  m.impl("cuda_cylinder_bin", &crossdepth_ops::cylinder_bin_cuda);
  m.impl("cuda_bucket_sort", &crossdepth_ops::bucket_sort_cuda);
  m.impl("cuda_window_neighbors", &crossdepth_ops::window_neighbors_cuda);
  m.impl("cuda_windowed_attention_fwd", &crossdepth_ops::windowed_attention_fwd_cuda);
  m.impl("cuda_windowed_attention_fwd_tiled",
         &crossdepth_ops::windowed_attention_fwd_tiled_cuda);
  m.impl("cuda_windowed_attention_bwd", &crossdepth_ops::windowed_attention_bwd_cuda);
  m.impl("cuda_windowed_attention_bwd_tiled",
         &crossdepth_ops::windowed_attention_bwd_tiled_cuda);
}

// An empty Python module: importing it runs the static registrations above.
extern "C" PyMODINIT_FUNC PyInit__C(void) {
  static PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C",
                                   "crossdepth_ops CUDA kernels (torch.ops.crossdepth_ops.cuda_*)",
                                   -1, nullptr};
  return PyModule_Create(&module_def);
}
