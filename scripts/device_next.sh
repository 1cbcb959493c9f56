#!/usr/bin/env bash
# The next device call, sized to the device time left (run inside the device tool's command):
#   bash scripts/device_next.sh full     # ~10 min: every CUDA test (pending first), timing
#   bash scripts/device_next.sh medium   # ~7 min: every CUDA test (pending first), 4x/1M timing
#   bash scripts/device_next.sh pending  # ~5.5 min: build (175 s), the CUDA tests, pending first,
#                                        #   for 140 s with memcheck and racecheck beside them
#   bash scripts/device_next.sh short    # ~4.5 min: the CUDA tests, pending first, for 140 s
#   bash scripts/device_next.sh tiny     # ~3 min: the CUDA tests, pending first, for 60 s
#   bash scripts/device_next.sh report   # ~10 min: the benchmark report on paper and 4x
#   bash scripts/device_next.sh goals    # ~5.5 min: the report's goal rows only (ours, dense SDPA
#                                        #   as PyTorch picks it, exact Flex) on paper and 4x
#   bash scripts/device_next.sh goals-1M # ~7 min: 4x kernel timing, the goal rows, then ours
#                                        #   at 1M (the forward against its floors)
#   bash scripts/device_next.sh warps    # ~6 min: 4x/1M timing with the eight-warp tiled
#                                        #   variants, then the CUDA tests (pending first) for 120 s
#   bash scripts/device_next.sh warps-short  # ~5 min: as warps, tests for 60 s, memcheck only
#   bash scripts/device_next.sh warps-tiny   # under 3 min: 4x timing, forced W, 35 s of tests
#   bash scripts/device_next.sh verify   # ~5 min: the CUDA tests (pending first) for 130 s,
#                                        #   memcheck, then 4x/1M timing of the forward's W
#   bash scripts/device_next.sh all-tests  # ~9.5 min: build, then every CUDA test in one pytest
#                                        #   run (no pending order, no sanitizers; H200: 392 s)
#   bash scripts/device_next.sh all-tests-4x  # ~9.5 min: build, every CUDA test in two pytest
#                                        #   runs at once (TEST_SHARDS=2), then 4x timing
#   bash scripts/device_next.sh all-tests-short  # under 7 min: as all-tests-4x, 240 s of tests
#   bash scripts/device_next.sh tiled-tiny  # under 4 min: build, the tiled kernels' tests and the
#                                        #   auto rules but the 4x rig's, in two runs, 4x timing
#   bash scripts/device_next.sh tiled-verify  # under 7 min: as tiled-tiny, then memcheck and
#                                        #   racecheck, then 4x and 1M timing
#   bash scripts/device_next.sh profile-4x-source  # ~5.5 min: build, then ncu's stall samples
#                                        #   by instruction and source line on the 4x backward
#                                        #   passes (scripts/ncu_source_summary.py summarises)
#   bash scripts/device_next.sh profile-4x  # ~5 min: build, torch.profiler per-kernel times at
#                                        #   4x, then ncu on the 4x backward kernels
#                                        #   (auto: the warp kernel; CROSSDEPTH_OPS_CUDA_BWD=tiled
#                                        #   in the environment profiles the tiled passes)
# Each builds (sm_90); the test sizes run the CUDA tests with the sanitizers beside them, the
# ones listed in scripts/gpu_tests_pending.txt (when it exists: never run on a GPU; whole ids,
# or a test function's id for all its parametrizations) first, then the rest in file order;
# report and goals run the benchmark report. Files come back through scripts/device_call.sh
# ($OUT/all.tar.gz, summaries).
# Pick the size from `status`'s budget_left_s: full, all-tests or all-tests-4x (timeout_s 600) from
# 800 s, medium (timeout_s 450) from 620 s, warps (timeout_s 400) from 560 s, all-tests-short
# (timeout_s 420) from 540 s, pending or profile-4x-source (timeout_s 350) from 500 s, short
# (timeout_s 300) from 460 s, verify (timeout_s 340) from 450 s, goals-1M (timeout_s 490) from
# 600 s, warps-short or profile-4x (timeout_s 320) from 440 s, goals (timeout_s 365) from 500 s,
# tiled-tiny (timeout_s 240) from 380 s, tiled-verify (timeout_s 540) from 620 s, tiny
# (timeout_s 230) or warps-tiny (timeout_s 170) from 360 s; below 360 s make no
# call (refused as too little time and still charged: at 359 s left, 2026-12-22, a refusal cost 180
# s). A failed start costs about 180 s (H100, then H200), so one failing from under 540 s ends the
# session's device time. benchmarks/notes_cuda.md records each call and its cost.
# Builds take 100-162 s (16 jobs, 2026-12-22/24), but one H200 host took 223 s for the two
# tiled backward objects alone (2026-12-24 00:48): the sizes whose T_BUILD is below 160 s
# (all but all-tests-4x, goals, goals-1M, pending, profile-4x-source and tiled-verify) may stop
# in the build; raise it there.
# PATCHES (space-separated patch files under scripts/patches/, the ones waiting for a GPU) are
# applied to this copy of the tree first (scripts/apply_patches.sh), so the build, the test
# ids and the pending list are the patched tree's (on the device its copy; locally, yours).
# Under PATCHES even a warm machine builds everything (the device's copy puts the unpatched
# files back and the patch rewrites them, newer than every object: 2026-12-23 23:43, tiny's
# 125 s build ran out), so pick one of the sizes above whose T_BUILD is 160 s or more.
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/cuda_tests.sh
size=${1:-short}
pending=scripts/gpu_tests_pending.txt
first=build
after=
direct=  # the sizes without test ids: device_run.sh's stages, run as they are
# cuda_timing.py's forced-warps variants (W = 4 and 8 forced; the default takes 8 for 4x, 4 for 1M),
# or TIMING_VARIANTS where set (cuda_timing.py's variant names, comma-separated)
warps_variants=${TIMING_VARIANTS:-tiled_w4,tiled_w8,tiled_w8_s2,tiled_w8_s4}
case $size in
    full)
        limit=560
        export T_BUILD=150 T_TEST=280 T_SANITIZE=60 T_TIMING=120
        export CUDA_TIMING_VARIANTS=$warps_variants
        after=timing
        ;;
    medium)
        limit=400
        export T_BUILD=150 T_TEST=190 T_SANITIZE=50 T_TIMING=60
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=$warps_variants
        after=timing
        ;;
    warps)
        limit=370
        export T_BUILD=150 T_TEST=120 T_SANITIZE=50 T_TIMING=90
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=$warps_variants
        first="build timing"
        ;;
    warps-short)
        limit=300
        export T_BUILD=150 T_TEST=60 T_SANITIZE=60 SAN_TOOLS=memcheck T_TIMING=90
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=$warps_variants
        first="build timing"
        ;;
    warps-tiny)
        limit=160
        export T_BUILD=90 T_TEST=35 T_SANITIZE=30 SAN_TOOLS=memcheck T_TIMING=35
        export CUDA_TIMING_CONFIGS=4x CUDA_TIMING_VARIANTS=tiled_w4,tiled_w8
        first="build timing"
        ;;
    verify)
        limit=300
        export T_BUILD=110 T_TEST=130 T_SANITIZE=40 SAN_TOOLS=memcheck T_TIMING=70
        export CUDA_TIMING_CONFIGS=4x,1M CUDA_TIMING_VARIANTS=tiled_w4,tiled_w8
        after=timing
        ;;
    pending)
        # the pending ids first (scripts/gpu_tests_pending.txt, when it exists; 24 ids took 69 s
        # on an H100, 2026-12-23), then the other CUDA tests, with memcheck and racecheck
        # beside them; builds took 121-162 s on 2026-12-22/23
        limit=330
        export T_BUILD=175 T_TEST=140 T_SANITIZE=70
        ;;
    short)
        limit=260
        export T_BUILD=110 T_TEST=140 T_SANITIZE=50
        ;;
    tiny)
        limit=190
        export T_BUILD=125 T_TEST=60 T_SANITIZE=40
        ;;
    report)
        limit=560
        export T_BUILD=120 T_BENCH=420 BENCH_ARGS="--configs paper,4x"
        direct="build bench"
        ;;
    goals|goals-1M)
        # dense: PyTorch's own SDPA choice only (faster than flash-pinned at C = 48; with both,
        # the 100 s budget ran out before the 4x auto row on an H200, 2026-12-21 21:55).
        # Budget 150 s: exact Flex's first compile (its paper grid row) took 64 s on an H100
        # host on 2026-12-22 and 107 s on another on 2026-12-23, where 110 s then left no 4x row.
        export T_BENCH=175
        export BENCH_ARGS="--configs paper,4x --methods ours[cuda],sdpa_dense_auto,flex_exact --budget-s 150"
        if [ "$size" = goals ]; then
            limit=345
            export T_BUILD=170  # builds took 112-162 s on 2026-12-22/23 (105 s no longer does)
            direct="build bench"
        else
            # and the 1M rows of ours (the forward against its floors) in a second report,
            # and the 4x kernels' timing (cuda_timing.py, with dense SDPA) before both
            limit=470
            export T_BUILD=200 T_TIMING=60 CUDA_TIMING_CONFIGS=4x
            export CUDA_TIMING_VARIANTS=${TIMING_VARIANTS:-tiled_plain}
            export T_BENCH2=90 BENCH2_ARGS="--configs 1M --methods ours[cuda] --budget-s 60"
            direct="build timing bench"
        fi
        ;;
    profile-4x)
        limit=290
        export T_BUILD=100 T_PROFILE=60 T_NCU=100 PROFILE_ARGS="--configs 4x"
        export NCU_CONFIGS=4x NCU_KERNELS=attention_bwd
        direct="build profile"
        ;;
    profile-4x-source)
        # build, then ncu's stall samples by SASS instruction and source line on the 4x
        # backward's two passes (device_run.sh's ncusrc stage; first run on an H100, 2026-12-23)
        limit=330
        export T_BUILD=175 T_NCU=130  # ncusrc's defaults: NCU_CONFIGS=4x, attention_bwd
        direct="build ncusrc"
        ;;
    all-tests)
        limit=570
        export T_BUILD=125 T_TEST=435
        direct="build test"  # no TESTS: device_run.sh's default test paths
        ;;
    all-tests-4x|all-tests-short)
        # every CUDA test in two pytest runs side by side (TEST_SHARDS), then 4x timing;
        # short: under 7 minutes (240 s of tests, 45 s of timing)
        if [ "$size" = all-tests-4x ]; then
            # 360 s of tests: on an H200 (2026-12-22 13:20) one of two round-robin shards
            # needed more than 330 s; the shards are now dealt by recorded durations
            limit=575
            export T_BUILD=180 T_TEST=360 T_TIMING=60
        else
            limit=400
            export T_BUILD=110 T_TEST=240 T_TIMING=45
        fi
        export TEST_SHARDS=2 CUDA_TIMING_CONFIGS=4x CUDA_TIMING_VARIANTS=$warps_variants
        direct="build test timing"
        ;;
    tiled-tiny|tiled-verify)
        # the tiled kernels' tests and the auto rules but the 4x rig's (two shards; about
        # 110 s of tests in one run on an H200, 2026-12-21), then 4x timing; verify: memcheck
        # and racecheck between them, and 1M timing too
        if [ "$size" = tiled-tiny ]; then
            limit=220
            export T_BUILD=105 T_TEST=75 T_TIMING=40 CUDA_TIMING_CONFIGS=4x
            direct="build test timing"
        else
            limit=470
            export T_BUILD=200 T_TEST=90 T_SANITIZE=45 T_TIMING=90 CUDA_TIMING_CONFIGS=4x,1M
            direct="build test sanitize timing"
        fi
        export TEST_SHARDS=2 CUDA_TIMING_VARIANTS=${TIMING_VARIANTS:-tiled_plain}
        match_ids='tiled|test_auto_'
        skip_ids='\[4x-'
        ;;
    *)
        echo "usage: device_next.sh full|medium|warps|warps-short|warps-tiny|verify|pending|short|tiny|report|goals|goals-1M|all-tests|all-tests-4x|all-tests-short|tiled-tiny|tiled-verify|profile-4x|profile-4x-source"; exit 2 ;;
esac
# shellcheck disable=SC2086
bash scripts/apply_patches.sh ${PATCHES:-} || exit 1
if [ -n "${match_ids:-}" ]; then  # the sizes with a subset of the test ids
    TESTS=$(test_ids $CUDA_TESTS | grep -E "$match_ids" | grep -vE "$skip_ids" | tr '\n' ' ')
    [ -n "$TESTS" ] || { echo "no test ids match $match_ids"; exit 1; }
    export TESTS
fi
if [ -n "$direct" ]; then  # the direct sizes
    # shellcheck disable=SC2086
    exec bash scripts/device_call.sh "$limit" bash scripts/device_run.sh $direct
fi

# Every test id of $CUDA_TESTS (collected without the extension: the ids do not depend on it):
# TESTS_FIRST the pending ones, in the pending list's order, TESTS the others (device_run.sh
# runs TESTS_FIRST in a pytest of its own first, with CROSSDEPTH_OPS_TEST_ORDER=args: without
# it pytest groups the tests by the rig fixture's parameter, and on 2026-12-23 the slow 4x rig
# ids listed last ran first and held the 60-140 s stages); TESTS the plain paths when
# collecting fails.
ids=$(test_ids $CUDA_TESTS)
TESTS_FIRST=
if [ -z "$ids" ]; then
    TESTS=$CUDA_TESTS
elif [ -f "$pending" ]; then
    # whole ids, or a test function's id standing for all its parametrizations (pending_ids)
    TESTS_FIRST=$(pending_ids "$pending" <<< "$ids" | tr '\n' ' ')
    TESTS=$(pending_ids "$pending" -v <<< "$ids" | tr '\n' ' ')
else
    TESTS=$(tr '\n' ' ' <<< "$ids")
fi
# Build, the tests with the sanitizers beside them, then $after: scripts/device_patched.sh
# (no patches), under device_call.sh (scratch $OUT, time limit).
export TESTS TESTS_FIRST PATCHES="" FIRST_STAGES="$first" AFTER_STAGES="$after"
exec bash scripts/device_call.sh "$limit" bash scripts/device_patched.sh
