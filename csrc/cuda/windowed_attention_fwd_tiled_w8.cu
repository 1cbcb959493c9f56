// The tiled forward's kernels with eight warps per block (its default for strips of several
// cells; layout.h tiled_layout): their own translation unit, so they compile beside the
// four-warp ones (windowed_attention_fwd_tiled.cu, which has the design and the host code).
#include "cuda/tiled_fwd.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

void launch_fwd_tiled_w8(const FwdTiledArgs& a) { launch_fwd_tiled_for<8>(a); }

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
