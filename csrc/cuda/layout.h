// The launch configuration of the attention kernels as pure functions of the problem's sizes:
// which kernel (warp-level or tiled tensor-core), the warp kernels' lane groups, and the tiled
// kernels' layout (cells per strip S, heads per block G, warps per block W, pipelined staging).
// Host code in plain C++ (no ATen, no CUDA headers), so a host compiler can test it
// (tests/test_cuda_layout_host.py); docs/kernels.md explains the choices. No value here depends
// on anything but the arguments: no environment, no device query. The override arguments exist
// for tests and benchmarks (they reach the op schemas as optional trailing arguments); a
// layout never changes which candidates a query sees, only how the work is cut into blocks.
#pragma once

#include <cstddef>
#include <cstdint>

#include "fastdiv.h"

namespace crossdepth_ops {
namespace cuda {

// ------------------------------------------------------------------- warp-level kernels

// Lanes that the warp kernels give C channels with at most kE channels a lane: the smallest
// power of two L <= 32 (a warp) with L * kE >= C, or 0 where even 32 lanes of kE are too few.
constexpr int lanes_for(int64_t C, int kE) {
  for (int L = 1; L <= 32; L *= 2) {
    if (L * kE >= C) return L;
  }
  return 0;
}

// Whether the warp kernels take the wide lane groups (kE2 channels a lane) rather than the
// narrow ones (kE): whichever wastes fewer channel slots L * E - C, kE on a tie. The lanes of
// one warp serve 32 / L heads of one token, which all walk the same window, so fewer lanes a
// head (a wider E) mean fewer walks a token. At C = 48: kE = 8 gives 8 lanes of 8 channels (16
// of 64 slots idle, 4 heads a warp), kE2 = 12 gives 4 lanes of 12 (none idle, 8 heads a warp).
constexpr bool wide_lanes(int64_t C, int kE, int kE2) {
  const int l1 = lanes_for(C, kE), l2 = lanes_for(C, kE2);
  return l2 != 0 && (l1 == 0 || l2 * kE2 < l1 * kE);
}

// ------------------------------------------------------------ warp or tiled kernel

// The tiled kernels pay off once a window holds many keys: a 16-query tile and 64-key chunks
// are mostly padding for small windows. Both the forward and the backward take the tiled
// kernel from 32 expected keys a window (T * window^2 / n_cells, empty cells included); below,
// the warp kernels are faster (measured on an H100 at 12.5 and 50 expected keys).
constexpr int64_t kTiledFwdMinWindowKeys = 32;
constexpr int64_t kTiledBwdMinWindowKeys = 32;

// Whether T tokens on n_cells cells expect at least min_window_keys keys in a window of
// window x window cells.
constexpr bool large_windows(int64_t T, int64_t window, int64_t n_cells,
                             int64_t min_window_keys) {
  return T * window * window >= min_window_keys * n_cells;
}

// Which kernel a raw attention op runs: kAuto the tiled one where it is supported and the
// windows are large (large_windows), kWarp and kTiled force one (kTiled where it is not
// supported is an error of the op).
enum class KernelChoice { kAuto, kWarp, kTiled };

// --------------------------------------------------------------------- tiled kernels

namespace tile {

// Tile sizes: a warp's unit is 16 rows (one mma.m16n8k16 A tile), the window's keys are staged
// 64 at a time, and a window has at most 2 ranges of sorted positions a row (window <= 31).
constexpr int kRowsPerWarp = 16;
constexpr int kKeyChunk = 64;
constexpr int kMaxRanges = 64;

// The reference W of the register budget (tile_min_blocks).
constexpr int kTileWarps = 4;

// Blocks per SM the tiled forward's registers are budgeted for: 4 (up to 128 registers) for
// C <= 48, 3 (up to 170) for C <= 96, 2 above; with W = 8 warps a block, half the blocks (at
// least 1) for the same warps an SM. At C = 48 the fourth block hides more latency than the
// 8-12 bytes of spill that 128 registers cost in the key loop (3 blocks without spill measured
// slower at 1M).
constexpr int tile_min_blocks(int C, int W) {
  const int blocks = (C > 96 ? 2 : (C > 48 ? 3 : 4)) * kTileWarps / W;
  return blocks > 0 ? blocks : 1;
}

// Shared-memory row stride (elements) of a staged (kKeyChunk, C) tile: conflict-free fragments.
constexpr int64_t row_stride(int64_t C) { return C + 8; }

// Shared-memory stride (elements) between the staged tiles of consecutive heads: kKeyChunk
// rows, padded by C mod 64 elements so that a key's G head rows, adjacent in global memory,
// also follow each other in the banks (head stride = 2 C bytes mod 128). Unpadded (7,168 bytes
// at C = 48, 0 mod 128) the eight 16-byte stores of a phase that crosses from one head to the
// next hit the same banks twice. The padding is a multiple of 16 bytes (C is), so every tile
// stays 16-byte aligned; the fragment reads (row stride row_stride(C)) are unchanged.
constexpr int64_t head_stride(int64_t C) { return kKeyChunk * row_stride(C) + C % 64; }

// Dynamic shared memory of a tiled kernel with `heads` heads per block and head dim C: two
// staged chunks (K and V in the forward and the dQ pass, Q and dO in the dK/dV pass) of 16-bit
// elements; the pipelined kernels take twice this.
constexpr size_t tiled_smem_bytes(int64_t C, int heads) {
  return static_cast<size_t>(2) * heads * head_stride(C) * 2;
}

// The pipelined forward with 4 warps a block keeps its two buffers within this, so that the 4
// blocks an SM its registers are budgeted for at C <= 48 fit in shared memory.
constexpr size_t kPipeFwdSmemBytes = 48 * 1024;

// Which tiled kernel a layout is for: the forward, or the two backward passes (dQ, dK/dV).
enum class TiledKernel { kForward, kBackward };

// Explicit layout choices (tests, benchmarks): 0 (or, for pipelined, -1) keeps the rule below.
//   strip      cells per strip S, 1 .. 16 (clamped to what fits around the cylinder);
//   heads      heads per block G, 1, 2 or 4 (at most 2 for C > 64);
//   warps      warps per block W, 4 or 8 (the forward; the backward passes have only 4);
//   pipelined  1 the pipelined staging, 0 the plain one.
struct LayoutOverrides {
  int strip = 0;
  int heads = 0;
  int warps = 0;
  int pipelined = -1;
};

// Why `o` is not a valid override for `kernel`, or nullptr where it is.
inline const char* layout_overrides_error(const LayoutOverrides& o, TiledKernel kernel) {
  if (o.strip != 0 && (o.strip < 1 || o.strip > 16)) return "strip must be in [1, 16]";
  if (o.heads != 0 && o.heads != 1 && o.heads != 2 && o.heads != 4) {
    return "heads must be 1, 2 or 4";
  }
  if (kernel == TiledKernel::kForward && o.warps != 0 && o.warps != 4 && o.warps != 8) {
    return "warps must be 4 or 8";
  }
  if (kernel == TiledKernel::kBackward && o.warps != 0 && o.warps != 4) {
    return "warps must be 4 (the tiled backward has no other)";
  }
  if (o.pipelined < -1 || o.pipelined > 1) return "pipelined must be 0 or 1";
  return nullptr;
}

// Whether the staging is pipelined: chunk c + 1's rows load through cp.async into a second
// buffer while chunk c's products run, and chunk c + 2's tokens are staged after them. On for
// the backward passes (windows of many chunks: measured faster at 4x and at 1M) and for the
// forward where its strips are one cell (S = 1, the dense windows of 1M); the forward with
// strips of several cells holds one or two chunks a window, where the plain staging (two
// barriers a chunk, rows loaded through each key's own window position) measured faster.
// The same chunks in the same order either way: the results are bit-identical.
inline bool tiled_pipelined(TiledKernel kernel, int strip, const LayoutOverrides& o = {}) {
  if (o.pipelined >= 0) return o.pipelined == 1;
  return kernel == TiledKernel::kBackward || strip == 1;
}

// Cells per strip S (see tile_window.cuh Strip). A block takes one strip, so S cells share one
// staged window: (S + 2r)(2r + 1) window cells instead of S (2r + 1)^2, and a strip of S sparse
// cells fills 16-row tiles that one cell would leave mostly empty. S from the mean occupancy
// T / n_cells: the largest of 8, 4, 2 whose strips hold at most 2 W tokens on average in the
// forward and 4 W in the backward passes (measured best at 4x: S = 8 against 4 and 16), else
// 1; a strip's window must fit around the cylinder (S + 2r <= n_theta), else it shrinks (a
// forced S too). Results depend on S only through the order of the window's keys in the online
// softmax (within the low-precision tolerance; deterministic for each S).
inline int tiled_strip_cells(int64_t T, int64_t n_theta, int64_t r, int64_t n_cells, int warps,
                             TiledKernel kernel, const LayoutOverrides& o = {}) {
  int strip = 1;
  if (o.strip >= 1 && o.strip <= 16) {
    strip = o.strip;
  } else if (n_cells > 0) {
    const int64_t per_warp = kernel == TiledKernel::kBackward ? 4 : 2;
    for (int s = 8; s >= 2; s /= 2) {
      if (T * s <= per_warp * warps * n_cells) {
        strip = s;
        break;
      }
    }
  }
  while (strip > 1 && strip + 2 * r > n_theta) --strip;
  return strip;
}

// Heads per block G (1, 2 or 4). A block's W warps take (16-row tile, head) units; with G heads
// a strip of up to 16 W / G tokens keeps all W warps busy and stages each chunk's tokens once
// for G heads instead of once per head. G from the mean strip occupancy S T / n_cells: 4 when a
// strip's tokens fit W / 4 tiles, 2 for W / 2, else 1; no more than H needs, at most 2 for
// C > 64 (shared memory), and pipelined (two buffers) at most 2, 1 for C > 64. The pipelined
// forward with 4 warps a block also halves G until its two buffers take at most
// kPipeFwdSmemBytes, so that the 4 blocks an SM its registers are budgeted for at C <= 48 fit
// (at C = 48: G = 1, measured faster at 1M than G = 2; at C = 32 G = 2 fits). The backward
// passes, whose registers allow 3 blocks only, keep G = 2. A forced G is kept (but at most 2 for
// C > 64). The result does not depend on G (same chunks, same order, same arithmetic per row
// and head).
inline int tiled_heads_per_block(int64_t T, int64_t H, int64_t C, int64_t n_cells, int strip,
                                 int warps, bool pipe, TiledKernel kernel,
                                 const LayoutOverrides& o = {}) {
  int heads = 1;
  if (o.heads == 1 || o.heads == 2 || o.heads == 4) {
    heads = o.heads;
  } else if (n_cells > 0) {
    const int64_t tiles =
        (T * strip + n_cells * kRowsPerWarp - 1) / (n_cells * kRowsPerWarp);
    heads = tiles <= warps / 4 ? 4 : tiles <= warps / 2 ? 2 : 1;
    while (heads > 1 && heads / 2 >= H) heads /= 2;  // no block of mostly absent heads
    const int pipe_max = C > 64 ? 1 : 2;
    if (pipe && heads > pipe_max) heads = pipe_max;
    if (pipe && kernel == TiledKernel::kForward && warps == 4 && tile_min_blocks(C, 4) == 4) {
      while (heads > 1 && 2 * tiled_smem_bytes(C, heads) > kPipeFwdSmemBytes) heads /= 2;
    }
  }
  if (C > 64 && heads > 2) heads = 2;
  return heads;
}

// The launch layout of a tiled kernel: S cells per strip, strips per grid row, strips in all
// (blocks along x, plus one block for the tokens off the grid), G heads per block, W warps per
// block and whether the staging is pipelined.
struct TiledLayout {
  int strip;
  FastDiv strips_per_row;  // .d the strips per row
  int64_t n_strips;
  int heads;
  int warps;
  bool pipe;
};

// The layout for T tokens of H heads of dim C on a grid of n_cells cells in rows of n_theta,
// window radius r. W: 8 for the forward where its strips hold several cells, else 4 (the
// backward passes always 4). A block runs its units W at a time and stages the window's chunks
// once per W units, so with 8 warps a strip of up to twice the rows (or heads) stages its
// window once (measured faster for the 4x forward); where a strip is one cell its window serves
// one cell, so 8 warps save no staging (measured slower at 1M); the backward's dQ pass holds
// so many registers that one 8-warp block fits an SM where three 4-warp ones did (measured
// slower at 4x). The result does not depend on W.
inline TiledLayout tiled_layout(int64_t T, int64_t H, int64_t C, int64_t n_theta, int64_t r,
                                int64_t n_cells, TiledKernel kernel,
                                const LayoutOverrides& o = {}) {
  TiledLayout l{};
  l.warps = o.warps != 0 ? o.warps : kernel == TiledKernel::kForward ? 8 : 4;
  l.strip = tiled_strip_cells(T, n_theta, r, n_cells, l.warps, kernel, o);
  // Unforced, one-cell strips take 4 warps. S = 1 with 8 warps is S = 1 with 4 too (4 warps
  // allow fewer tokens a strip, and a forced or clamped S is the same for both), so only W and
  // then G change.
  if (o.warps == 0 && l.strip == 1) l.warps = 4;
  l.strips_per_row = make_fastdiv((n_theta + l.strip - 1) / l.strip);
  l.n_strips = n_cells / n_theta * l.strips_per_row.d;
  l.pipe = tiled_pipelined(kernel, l.strip, o);
  l.heads = tiled_heads_per_block(T, H, C, n_cells, l.strip, l.warps, l.pipe, kernel, o);
  return l;
}

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
