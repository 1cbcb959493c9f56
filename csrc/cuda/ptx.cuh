// PTX wrappers of the tiled tensor-core kernels: bf16/f16 packing, ldmatrix, cp.async and
// mma.sync m16n8k16 (sm_80+; __trap() where the target is older, see tiled_host.cuh's
// mma_code_loaded for how the host keeps such code from running).
#pragma once

#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <cuda_bf16.h>
#include <cuda_fp16.h>

#include <cstdint>

namespace crossdepth_ops {
namespace cuda {
namespace tile {

// Two floats packed into one 32-bit register of the input's 16-bit type (lo in the low half).
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::BFloat16*) {
  const __nv_bfloat162 p = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}
__device__ __forceinline__ uint32_t pack2(float lo, float hi, c10::Half*) {
  const __half2 p = __floats2half2_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&p);
}

// x.lo * y.lo + x.hi * y.hi in float, for two registers of two 16-bit values each (pack2's
// layout).
__device__ __forceinline__ float dot2(uint32_t x, uint32_t y, c10::BFloat16*) {
  const float2 a = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&x));
  const float2 b = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&y));
  return fmaf(a.y, b.y, a.x * b.x);
}
__device__ __forceinline__ float dot2(uint32_t x, uint32_t y, c10::Half*) {
  const float2 a = __half22float2(*reinterpret_cast<const __half2*>(&x));
  const float2 b = __half22float2(*reinterpret_cast<const __half2*>(&y));
  return fmaf(a.y, b.y, a.x * b.x);
}

// Four 8x8 matrices of 16-bit elements from shared memory, one instruction (ldmatrix, sm_75+):
// lanes 8j .. 8j + 7 give the 16-byte-aligned row addresses of matrix j, and r[j] receives
// matrix j's elements (row gid, columns 2 tig, 2 tig + 1), or with Trans (row 2 tig and
// 2 tig + 1, column gid), lo in the low half: the fragments of mma_16816's A and B operands.
template <bool Trans>
__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const void* row) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 750
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(row));
  if constexpr (Trans) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
  } else {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
  }
#else
  __trap();
#endif
}

// 16 bytes from global to shared memory without passing through registers (cp.async, sm_80+):
// where `ok` is false nothing is read and the 16 bytes are zero-filled (`src` must still be a
// valid address). The copies of one thread form groups (cp_async_commit); cp_async_wait<N>
// returns once at most N of its groups are in flight; a barrier after it makes the data
// visible to the block.
__device__ __forceinline__ void cp_async_16(void* dst, const void* src, bool ok) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  const auto addr = static_cast<uint32_t>(__cvta_generic_to_shared(dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n"
               :
               : "r"(addr), "l"(src), "r"(ok ? 16 : 0));
#else
  __trap();
#endif
}
__device__ __forceinline__ void cp_async_commit() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.commit_group;\n" ::);
#endif
}
template <int N>
__device__ __forceinline__ void cp_async_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N));
#endif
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

}  // namespace tile
}  // namespace cuda
}  // namespace crossdepth_ops
