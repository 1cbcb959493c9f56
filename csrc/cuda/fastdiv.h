// Division by a divisor fixed for a whole launch, as a multiply-high and a shift.
//
// A 32-bit integer division on the GPU is a float reciprocal and about a dozen dependent
// integer instructions; the tiled kernels divide a key's cell by n_theta for every key they
// stage, and each block its strip index by the strips per row. For a divisor d known on the
// host, q = floor(n / d) is (umulhi(n, m) + n) >> l for every 32-bit n, with l = ceil(log2 d)
// and m = floor(2^32 (2^l - d) / d) + 1 (Granlund and Montgomery, "Division by invariant
// integers using multiplication", 1994, section 4; the sum is taken in 64 bits, so it cannot
// overflow). Dividends or divisors of 2^32 and more take the plain 64-bit division.
//
// Plain C++ with __host__ __device__ under nvcc, so that a host compiler can test it
// (tests/test_fastdiv.py checks it against `/` on edge and random values).
#pragma once

#include <cstdint>

#if defined(__CUDACC__)
#define CROSSDEPTH_OPS_HD __host__ __device__ __forceinline__
#else
#define CROSSDEPTH_OPS_HD inline
#endif

namespace crossdepth_ops {
namespace cuda {

// The divisor d >= 1 and, where d < 2^32, its multiplier and shift.
struct FastDiv {
  int64_t d;
  uint32_t mul;
  uint32_t shift;
};

// FastDiv for the divisor d (d >= 1; the caller checks it).
inline FastDiv make_fastdiv(int64_t d) {
  FastDiv f{d, 0u, 0u};
  if (d < 1 || (d >> 32) != 0) return f;  // only the 64-bit path is used
  uint32_t l = 0;
  while ((uint64_t{1} << l) < static_cast<uint64_t>(d)) ++l;  // ceil(log2 d), 0 .. 32
  const uint64_t two_l = uint64_t{1} << l;
  // (2^l - d) < d, so the quotient fits in 32 bits: 2^32 (2^l - d) / d < 2^32
  f.mul = static_cast<uint32_t>(((two_l - static_cast<uint64_t>(d)) << 32) /
                                static_cast<uint64_t>(d) + 1);
  f.shift = l;
  return f;
}

// floor(n / f.d) for a 32-bit n and f.d < 2^32.
CROSSDEPTH_OPS_HD uint32_t fastdiv_u32(uint32_t n, const FastDiv& f) {
#if defined(__CUDA_ARCH__)
  const uint32_t hi = __umulhi(n, f.mul);
#else
  const uint32_t hi = static_cast<uint32_t>((static_cast<uint64_t>(n) * f.mul) >> 32);
#endif
  return static_cast<uint32_t>((static_cast<uint64_t>(hi) + n) >> f.shift);
}

// a / f.d for a >= 0: multiply-high and shift where a and f.d fit in 32 bits (the usual
// case), else the 64-bit division.
CROSSDEPTH_OPS_HD int64_t div_nonneg(int64_t a, const FastDiv& f) {
  if (((a | f.d) >> 32) == 0) {
    return static_cast<int64_t>(fastdiv_u32(static_cast<uint32_t>(a), f));
  }
  return a / f.d;
}

}  // namespace cuda
}  // namespace crossdepth_ops
