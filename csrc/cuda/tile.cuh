// Device and host helpers of the tiled tensor-core kernels (windowed_attention_fwd_tiled.cu,
// windowed_attention_bwd_tiled.cu): tile sizes, bf16/f16 packing, mma.sync m16n8k16, the
// window's ranges of sorted positions in shared memory, and 16-byte aligned inputs.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>

#include "cuda/common.cuh"

namespace crossdepth_ops {
namespace cuda {
namespace tile {

constexpr int kTileWarps = 4;
constexpr int kTileThreads = kTileWarps * kWarpSize;
constexpr int kRowsPerWarp = 16;
constexpr int kKeyChunk = 64;
constexpr int kMaxRanges = 64;  // 2 per window row: window <= 31

// Two floats packed into one 32-bit register of the input's 16-bit type (lo in the low half).
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::BFloat16*) {
  const __nv_bfloat162 p = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::Half*) {
  const __half2 p = __floats2half2_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}

// Two 16-bit values (raw bits) packed into one register, lo in the low half.
__device__ __forceinline__ uint32_t pack_bits(uint16_t lo, uint16_t hi) {
  return static_cast<uint32_t>(lo) | (static_cast<uint32_t>(hi) << 16);
}

// d += a * b on tensor cores: A 16x16 (row), B 16x8 (col), D 16x8 float32; TYPE is the PTX
// type of A and B (bf16 or f16).
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
#define CROSSDEPTH_MMA_16816(TYPE)                                                            \
  asm volatile("mma.sync.aligned.m16n8k16.row.col.f32." TYPE "." TYPE                         \
               ".f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"                 \
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])                                \
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]))
#else
#define CROSSDEPTH_MMA_16816(TYPE) __trap()
#endif
__device__ __forceinline__ void mma_16816(float (&d)[4], const uint32_t (&a)[4],
                                          const uint32_t (&b)[2], c10::BFloat16*) {
  CROSSDEPTH_MMA_16816("bf16");
}
__device__ __forceinline__ void mma_16816(float (&d)[4], const uint32_t (&a)[4],
                                          const uint32_t (&b)[2], c10::Half*) {
  CROSSDEPTH_MMA_16816("f16");
}
#undef CROSSDEPTH_MMA_16816

// Fragment layout of mma.m16n8k16 (PTX ISA, "Matrix Fragments for mma.m16n8k16"), with
// gid = lane / 4 and tig = lane % 4:
//   A (16 x 16): a[0] = (gid, 2tig..2tig+1), a[1] = (gid+8, 2tig..), a[2] = (gid, 8+2tig..),
//                a[3] = (gid+8, 8+2tig..);
//   B (16 x 8):  b[0] = (2tig..2tig+1, gid), b[1] = (8+2tig..8+2tig+1, gid);
//   D (16 x 8):  d[0..1] = (gid, 2tig..2tig+1), d[2..3] = (gid+8, 2tig..2tig+1).

// Thread 0 writes the window of `cell` as non-empty ranges of sorted positions: range i is
// [begin[i], begin[i] + start[i + 1] - start[i]), start[0] = 0; returns (via *n) their count.
__device__ __forceinline__ void window_ranges(int64_t cell, const WindowGeom& g,
                                              const int64_t* __restrict__ offsets,
                                              int64_t* begin, int64_t* start, int* n) {
  int count = 0;
  start[0] = 0;
  for_each_window_range(cell, g, offsets, [&](int64_t b, int64_t e) {
    if (e > b) {
      begin[count] = b;
      start[count + 1] = start[count] + (e - b);
      ++count;
    }
  });
  *n = count;
}

// Sorted position of the idx-th key of the window (idx < start[n]).
__device__ __forceinline__ int64_t window_position(int64_t idx, const int64_t* begin,
                                                   const int64_t* start) {
  int j = 0;
  while (idx >= start[j + 1]) ++j;
  return begin[j] + (idx - start[j]);
}

template <typename T>
struct TypeTag {
  using type = T;
};

// A 16-byte aligned contiguous copy (the kernel reads K/V rows as 16-byte vectors).
inline at::Tensor aligned_contiguous(const at::Tensor& t) {
  at::Tensor c = t.contiguous();
  if (reinterpret_cast<uintptr_t>(c.data_ptr()) % 16 != 0) c = c.clone();
  return c;
}

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
