#!/usr/bin/env bash
# The next device call, sized to the device time left (run inside the device tool's command):
#   bash scripts/device_next.sh full     # ~10 min: every strip/sorted variant, all tests, public
#   bash scripts/device_next.sh medium   # ~7 min: main variants, all tests, public
#   bash scripts/device_next.sh short    # ~4.5 min: 4x and 1M timings, the tiled/random tests
#   bash scripts/device_next.sh tiny     # ~3 min: 4x and 1M timings, the forced-tiled tests
# Each applies scripts/patches/strips-sorted.patch (while it exists), builds (sm_90), times the
# kernels first (the numbers the patch is for), then runs the CUDA tests with the sanitizers
# beside them, then (full, medium) scripts/profile_public.py. Files come back through
# scripts/device_call.sh ($OUT/all.tar.gz, summaries).
set -uo pipefail
cd "$(dirname "$0")/.."
size=${1:-short}
patch_file=scripts/patches/strips-sorted.patch
all_tests="tests/test_cuda_backend.py tests/test_cuda_random.py"
case $size in
    full)
        limit=560
        export CUDA_TIMING_VARIANTS=tiled_s1,tiled_s2,tiled_s4,tiled_h1,tiled_sorted,tiled_sorted_h1
        export T_BUILD=150 T_TIMING=200 T_TEST=200 T_SANITIZE=60 T_PUBLIC=50
        export TESTS="$all_tests --deselect tests/test_cuda_backend.py::test_attention_matches_reference_fp[4x-1f-dtype0]"
        after=public
        ;;
    medium)
        limit=400
        export CUDA_TIMING_VARIANTS=tiled_s1,tiled_s2,tiled_sorted
        export T_BUILD=120 T_TIMING=120 T_TEST=150 T_SANITIZE=50 T_PUBLIC=40
        export TESTS="$all_tests --deselect tests/test_cuda_backend.py::test_attention_matches_reference_fp[4x-1f-dtype0]"
        after=public
        ;;
    short)
        limit=260
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=tiled_s1,tiled_sorted
        export T_BUILD=110 T_TIMING=90 T_TEST=110 T_SANITIZE=50
        # TESTS is split on spaces, so -k takes (a)or(b) without them.
        export TESTS="$all_tests -k (tiled)or(random)or(matches_reference)"
        after=
        ;;
    tiny)
        limit=190
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=tiled_s1
        export T_BUILD=90 T_TIMING=60 T_TEST=60 T_SANITIZE=40
        export TESTS="$all_tests -k tiled"
        after=
        ;;
    *)
        echo "usage: device_next.sh full|medium|short|tiny"; exit 2 ;;
esac
# Patches (while the file exists), build and timing, then the tests with the sanitizers beside
# them, then $after: scripts/device_patched.sh, under device_call.sh (scratch $OUT, time limit).
PATCHES=$([ -f "$patch_file" ] && echo "$patch_file")
export PATCHES FIRST_STAGES="build timing" AFTER_STAGES="$after"
exec bash scripts/device_call.sh "$limit" bash scripts/device_patched.sh
