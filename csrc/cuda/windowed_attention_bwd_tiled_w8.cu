// The tiled backward's kernels with eight warps per block (CROSSDEPTH_OPS_CUDA_TILED_WARPS=8;
// tile::tiled_layout): their own translation unit, so they compile beside the four-warp ones
// (windowed_attention_bwd_tiled.cu, which has the design and the host code).
#include "cuda/tiled_bwd.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

void launch_bwd_tiled_pass_w8(const BwdPassArgs& a) { launch_bwd_tiled_pass_for<8>(a); }

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
