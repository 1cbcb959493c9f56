// Shared device helpers of the crossdepth_ops CUDA kernels.
//
// The window traversal below (for_each_window_range / for_each_candidate) is THE definition
// of a query's candidate set on the GPU (docs/spec.md section 3, docs/backends.md "Derived
// quantities"); window_neighbors and the tiled attention kernels walk windows through it.
// The warp-level attention kernels use group_for_each_candidate, the same walk with its
// loads spread over a lane group: it visits the same candidates in the same order (a model
// of both agreed on 3,000 random grids; the CUDA tests hold the attention to the reference
// on every lane-group size).
#pragma once

#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <type_traits>

#include "fastdiv.h"

namespace crossdepth_ops {
namespace cuda {

constexpr int kWarpSize = 32;

// Blocks needed to give `n` items one thread (or one warp, with per_block = warps) each.
inline int64_t blocks_for(int64_t n, int64_t per_block) {
  return n <= 0 ? 1 : (n + per_block - 1) / per_block;
}

// Accumulation type: float32 for every floating dtype but float64.
template <typename scalar_t>
struct AccType {
  using type = float;
};
template <>
struct AccType<double> {
  using type = double;
};

// Second line of validation (the Python boundary checks first, crossdepth_ops/checks.py):
// a CUDA tensor of the given dtype and rank.
inline void check_input(const at::Tensor& t, const char* name, at::ScalarType dtype,
                        int64_t dim) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor, got device ", t.device());
  TORCH_CHECK(t.scalar_type() == dtype, name, " must have dtype ", dtype, ", got ",
              t.scalar_type());
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions, got shape ", t.sizes());
}

// check_input, and t on `device` (the op's other inputs'): a kernel must not read a tensor of
// another GPU through a pointer of this one.
inline void check_input(const at::Tensor& t, const char* name, at::ScalarType dtype,
                        int64_t dim, const at::Device& device) {
  check_input(t, name, dtype, dim);
  TORCH_CHECK(t.device() == device, name, " must be on ", device, " (the other inputs'), got ",
              t.device());
}

// op-reduction over the 32 lanes of a warp (all lanes take part); every lane gets the result.
// The butterfly order is fixed, so the result is bit-identical run to run.
template <typename T, typename Op>
__device__ __forceinline__ T warp_reduce(T x, Op op) {
#pragma unroll
  for (int m = kWarpSize / 2; m > 0; m >>= 1) x = op(x, __shfl_xor_sync(0xffffffffu, x, m));
  return x;
}

__device__ __forceinline__ float exp_acc(float x) { return expf(x); }
__device__ __forceinline__ double exp_acc(double x) { return exp(x); }
__device__ __forceinline__ float log_acc(float x) { return logf(x); }
__device__ __forceinline__ double log_acc(double x) { return log(x); }

// a / b for a >= 0, b > 0: in 32-bit arithmetic where both fit (the usual case; a 64-bit
// division is a long software sequence on the GPU, and the attention kernels do several per
// (token, head)), else in 64-bit.
__device__ __forceinline__ int64_t div_nonneg(int64_t a, int64_t b) {
  if (((a | b) >> 32) == 0) {
    return static_cast<int64_t>(static_cast<uint32_t>(a) / static_cast<uint32_t>(b));
  }
  return a / b;
}

// a mod b in [0, b) for any a, b > 0 (floor-mod).
__device__ __forceinline__ int64_t floor_mod(int64_t a, int64_t b) {
  if (a >= 0) return a - div_nonneg(a, b) * b;
  const int64_t m = -(a + 1);  // >= 0
  return b - 1 - (m - div_nonneg(m, b) * b);
}

// Static description of the window: the grid's shape, the window radius r = (K_W-1)/2 and
// the number of cells n_cells = n_frames * n_h * n_theta (offsets has n_cells + 1 entries);
// theta and h divide by n_theta and n_h (fastdiv.h).
struct WindowGeom {
  int64_t n_theta;
  int64_t n_h;
  int64_t r;
  int64_t n_cells;
  FastDiv theta;
  FastDiv h;
};

// A token takes part when its cell lies on the grid. The public layer cannot check cell
// values on CUDA without a host read, so the kernels treat any other value like -1 (invalid)
// rather than index out of bounds.
__device__ __forceinline__ bool on_grid(int64_t cell, const WindowGeom& g) {
  return cell >= 0 && cell < g.n_cells;
}

// The window of a grid whose bucket offsets are `offsets` ((n_frames * n_h * n_theta + 1,)).
inline WindowGeom make_geom(int64_t n_theta, int64_t n_h, int64_t window,
                            const at::Tensor& offsets, const at::Device& device) {
  TORCH_CHECK(n_theta >= 1 && n_h >= 1, "n_theta and n_h must be >= 1, got ", n_theta, " and ",
              n_h);
  TORCH_CHECK(window >= 1 && window % 2 == 1, "window must be odd and >= 1, got ", window);
  check_input(offsets, "offsets", at::kLong, 1, device);
  const int64_t plane = n_h * n_theta;
  const int64_t n_cells = offsets.size(0) - 1;
  TORCH_CHECK(n_cells >= plane && n_cells % plane == 0,
              "offsets must have shape (n_frames * n_h * n_theta + 1,) with n_h * n_theta = ",
              plane, ", got ", offsets.sizes());
  return WindowGeom{n_theta, n_h, (window - 1) / 2, n_cells, make_fastdiv(n_theta),
                    make_fastdiv(n_h)};
}

// The rows of the window of `cell` (on the grid), in canonical order: rows v' ascending,
// then angular offsets d = -r .. min(r, n_theta - r - 1) ascending.
//
// Why ranges: in bucket order, the cells u'..u'' of one row are consecutive, so a row of
// the window is one range of sorted positions [offsets[c0], offsets[c1 + 1]), or two where
// the offsets wrap past n_theta. The d range has at most n_theta entries (it de-duplicates
// cells when n_theta <= 2r), so the cells u + d span at most one multiple of n_theta: at most
// two ranges per row (parts 0 and 1), and visiting part 0 before part 1 keeps d ascending.
struct WindowRows {
  int64_t first_row;  // offsets index of the first row's cell u' = 0
  int64_t n_rows;     // rows inside the grid, 1 .. 2r + 1
  int64_t a;          // first column of each row
  int64_t len;        // columns per row, 1 <= len <= n_theta
  int64_t n_theta;

  __device__ __forceinline__ bool wraps() const { return a + len > n_theta; }
  // [*begin, *end) of part `part` (0, or 1 where the row wraps; else empty) of row i.
  __device__ __forceinline__ void range(int64_t i, int part, const int64_t* __restrict__ offsets,
                                        int64_t* begin, int64_t* end) const {
    const int64_t row = first_row + i * n_theta;
    if (part == 0) {
      *begin = offsets[row + a];
      *end = offsets[row + (wraps() ? n_theta : a + len)];
    } else if (wraps()) {
      *begin = offsets[row];
      *end = offsets[row + a + len - n_theta];
    } else {
      *begin = *end = 0;
    }
  }
};

__device__ __forceinline__ WindowRows window_rows(int64_t cell, const WindowGeom& g) {
  // cell = (f * n_h + v) * n_theta + u
  const int64_t fv = div_nonneg(cell, g.theta);
  const int64_t f = div_nonneg(fv, g.h);
  const int64_t v = fv - f * g.n_h;
  const int64_t u = cell - fv * g.n_theta;
  const int64_t d_hi = g.r < g.n_theta - g.r - 1 ? g.r : g.n_theta - g.r - 1;
  const int64_t a = floor_mod(u - g.r, g.n_theta);
  const int64_t v_lo = v - g.r < 0 ? 0 : v - g.r;
  const int64_t v_hi = v + g.r > g.n_h - 1 ? g.n_h - 1 : v + g.r;
  return WindowRows{(f * g.n_h + v_lo) * g.n_theta, v_hi - v_lo + 1, a, d_hi + g.r + 1,
                    g.n_theta};
}

// Calls fn(begin, end) for each contiguous range [begin, end) of SORTED positions that
// makes up the window rows `w`, in canonical order (rows ascending, part 0 before part 1).
template <typename Fn>
__device__ __forceinline__ void for_each_row_range(const WindowRows& w,
                                                   const int64_t* __restrict__ offsets,
                                                   Fn&& fn) {
  for (int64_t i = 0; i < w.n_rows; ++i) {
    for (int part = 0; part < (w.wraps() ? 2 : 1); ++part) {
      int64_t begin, end;
      w.range(i, part, offsets, &begin, &end);
      fn(begin, end);
    }
  }
}

// for_each_row_range over the window of `cell` (on the grid).
template <typename Fn>
__device__ __forceinline__ void for_each_window_range(int64_t cell, const WindowGeom& g,
                                                      const int64_t* __restrict__ offsets,
                                                      Fn&& fn) {
  for_each_row_range(window_rows(cell, g), offsets, fn);
}

// u of a cell on the grid (its column, cell mod n_theta), theta dividing by n_theta.
__device__ __forceinline__ int64_t cell_column(int64_t cell, const FastDiv& theta) {
  return cell - div_nonneg(cell, theta) * theta.d;
}

// Calls fn(s) for every candidate token s of a query with cell `cell` (on the grid) and camera
// `img`, in canonical order (docs/spec.md section 3). Cells hold valid tokens only, so the
// same-image test is the only per-candidate mask.
template <typename Fn>
__device__ __forceinline__ void for_each_candidate(int64_t cell, int64_t img,
                                                   bool exclude_same_image,
                                                   const WindowGeom& g,
                                                   const int64_t* __restrict__ order,
                                                   const int64_t* __restrict__ offsets,
                                                   const int64_t* __restrict__ image_id,
                                                   Fn&& fn) {
  for_each_window_range(cell, g, offsets, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      const int64_t s = order[p];
      if (exclude_same_image && image_id[s] == img) continue;
      fn(s);
    }
  });
}

// A group of L consecutive lanes of a warp (L a power of two, 1..32) that serves one item
// (a (token, head) pair of the attention kernels). Lane `sub` of the group holds channels
// sub, sub + L, sub + 2L, ... Shuffles name only the group's lanes, so the groups of a warp
// may diverge (different tokens walk different windows); within a group every lane follows
// the same control flow.
template <int L>
struct LaneGroup {
  static_assert(L >= 1 && L <= kWarpSize && (L & (L - 1)) == 0, "L: a power of two <= 32");
  unsigned mask;  // the group's lanes within the warp
  int sub;        // lane index within the group
  int base;       // the group's first lane within the warp

  __device__ __forceinline__ LaneGroup() {
    const int lane = static_cast<int>(threadIdx.x % kWarpSize);
    sub = lane % L;
    base = lane - sub;
    mask = L == kWarpSize ? 0xffffffffu : (((1u << (L % kWarpSize)) - 1u) << base);
  }
  // Sum over the group's lanes; every lane gets the total. Fixed butterfly order, so the
  // result is bit-identical run to run.
  template <typename T>
  __device__ __forceinline__ T sum(T x) const {
#pragma unroll
    for (int m = L / 2; m > 0; m >>= 1) x += __shfl_xor_sync(mask, x, m, L);
    return x;
  }
  // Lane j's x, on every lane of the group.
  template <typename T>
  __device__ __forceinline__ T bcast(T x, int j) const {
    return L == 1 ? x : __shfl_sync(mask, x, j, L);
  }
  // Bit j set where lane j of the group has pred.
  __device__ __forceinline__ unsigned ballot(bool pred) const {
    if (L == 1) return pred ? 1u : 0u;
    const unsigned all = __ballot_sync(mask, pred);
    return L == kWarpSize ? all : (all >> base) & ((1u << (L % kWarpSize)) - 1u);
  }
};

// for_each_candidate for a lane group: calls fn(s) on every lane of the group for every
// candidate s of the query (cell `cell` on the grid, camera `img`), in canonical order, with
// the same s on all lanes. The loads are spread over the group, so the chain of dependent
// memory reads per candidate shrinks: lane j reads the bounds of window range j (up to two
// ranges per row, the spec's row order), and then, range by range, sorted positions p + j and
// their image ids, L at a time; the surviving candidates are taken from a ballot in
// ascending p. Visits exactly for_each_candidate's candidates in its order.
template <int L, typename Fn>
__device__ __forceinline__ void group_for_each_candidate(
    const LaneGroup<L>& grp, int64_t cell, int64_t img, bool exclude_same_image,
    const WindowGeom& g, const int64_t* __restrict__ order, const int64_t* __restrict__ offsets,
    const int64_t* __restrict__ image_id, Fn&& fn) {
  const WindowRows w = window_rows(cell, g);
  const int64_t n_slots = 2 * w.n_rows;  // slot 2i + part: part `part` of row i
  for (int64_t s0 = 0; s0 < n_slots; s0 += L) {
    // Lane j: the bounds of slot s0 + j (empty where it does not exist).
    int64_t my_begin = 0, my_end = 0;
    const int64_t slot = s0 + grp.sub;
    if (slot < n_slots) {
      w.range(slot >> 1, static_cast<int>(slot & 1), offsets, &my_begin, &my_end);
    }
    const int n_here = static_cast<int>(n_slots - s0 < L ? n_slots - s0 : L);
    for (int j = 0; j < n_here; ++j) {
      const int64_t begin = grp.bcast(my_begin, j);
      const int64_t end = grp.bcast(my_end, j);
      for (int64_t p0 = begin; p0 < end; p0 += L) {
        const int64_t p = p0 + grp.sub;
        int64_t s = 0;
        bool keep = false;
        if (p < end) {
          s = order[p];
          keep = !(exclude_same_image && image_id[s] == img);
        }
        unsigned bits = grp.ballot(keep);
        while (bits != 0u) {
          const int b = __ffs(static_cast<int>(bits)) - 1;
          bits &= bits - 1u;
          fn(grp.bcast(s, b));
        }
      }
    }
  }
}

// group_for_each_candidate two candidates at a time: calls step(std::integral_constant<int,
// 2>{}, s) with s[0], s[1] the next two candidates in canonical order and, for an odd count,
// step(std::integral_constant<int, 1>{}, s) with s[0] the last one. A pair gives the kernels
// two independent chains of loads and reductions in flight instead of one. With Pairs false
// every candidate is a step of one (for kernels whose registers would not hold two).
template <bool Pairs, int L, typename Fn>
__device__ __forceinline__ void group_for_each_candidate_pair(
    const LaneGroup<L>& grp, int64_t cell, int64_t img, bool exclude_same_image,
    const WindowGeom& g, const int64_t* __restrict__ order, const int64_t* __restrict__ offsets,
    const int64_t* __restrict__ image_id, Fn&& step) {
  int64_t pending[2] = {0, 0};
  if constexpr (!Pairs) {
    group_for_each_candidate(grp, cell, img, exclude_same_image, g, order, offsets, image_id,
                             [&](int64_t s) {
      pending[0] = s;
      step(std::integral_constant<int, 1>{}, pending);
    });
    return;
  }
  bool held = false;
  group_for_each_candidate(grp, cell, img, exclude_same_image, g, order, offsets, image_id,
                           [&](int64_t s) {
    if (held) {
      pending[1] = s;
      step(std::integral_constant<int, 2>{}, pending);
    } else {
      pending[0] = s;
    }
    held = !held;
  });
  if (held) step(std::integral_constant<int, 1>{}, pending);
}

}  // namespace cuda
}  // namespace crossdepth_ops
