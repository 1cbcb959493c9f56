#!/usr/bin/env bash
# One device call for a tree with kernel patches not yet merged: apply PATCHES (in order) to
# this copy of the working tree, then build, run the CUDA tests with the sanitizers beside
# them, the kernel timings and the report (scripts/device_run.sh stages and variables).
#   PATCHES="scripts/patches/a.patch scripts/patches/b.patch" bash scripts/device_patched.sh
# Files: $OUT/run (tests, timing, report; device_run.sh's layout) and $OUT/san/run
# (sanitizer logs), $OUT/summary.txt and $OUT/san/summary.txt. FIRST_STAGES: the stages before
# the tests (default: build); AFTER_STAGES: the stages after them (default: timing bench; set
# but empty: none).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/benchmarks/out}
mkdir -p "$OUT"
# shellcheck disable=SC2086
PATCH_LOG=$OUT/patch.log bash scripts/apply_patches.sh ${PATCHES:-} | tee -a "$OUT/summary.txt"
[ "${PIPESTATUS[0]}" -eq 0 ] || exit 1
# shellcheck disable=SC2086
bash scripts/device_run.sh ${FIRST_STAGES:-build}
OUT=$OUT/san bash scripts/device_run.sh sanitize > /dev/null 2>&1 &
bash scripts/device_run.sh test
wait
cat "$OUT/san/summary.txt"
after=${AFTER_STAGES-timing bench}
# shellcheck disable=SC2086
[ -z "$after" ] || bash scripts/device_run.sh $after
