#!/usr/bin/env bash
# One script for the GPU machine: build the extension (sm_90), run the GPU tests, the
# sanitizers and the benchmark report, and leave everything under $OUT.
#   bash scripts/device_run.sh [build] [test] [sanitize] [timing] [profile] [ncusrc] [public]
#                              [bench] [model]
#   (default: all but profile, ncusrc and public; profile = per-kernel times via torch.profiler,
#   then ncu on the attention kernels, NCU_KERNELS a regex of kernel names; ncusrc = ncu's
#   stall samples by instruction and source line on NCU_KERNELS (default attention_bwd) at
#   NCU_CONFIGS (default 4x); public = where the public API's time goes,
#   scripts/profile_public.py on PUBLIC_CONFIG, default paper)
#   TESTS  the test paths to run on the GPU (default: scripts/cuda_tests.sh's CUDA_TESTS)
#   TESTS_FIRST  test ids run before TESTS, in a pytest run of their own (the pending ones)
#   TEST_SHARDS  N > 1: TESTS' ids dealt to N pytest runs at once on the one GPU, balanced by
#                the durations recorded in benchmarks/results (logs tests_s0 .. tests_s<N-1>;
#                default 1, one run)
#   BENCH_ARGS  extra arguments of benchmarks.report (e.g. --configs paper,4x)
#   BENCH2_ARGS  arguments of a second report run after the first (into $OUT/run/report2)
#   SAN_TOOLS  compute-sanitizer tools (default: memcheck racecheck)
#   PROFILE_ARGS  extra arguments of scripts/profile_cuda.py (e.g. --configs 4x)
#   NCU_OBJECTS  the ncusrc stage's objects to list by source line (a glob of build/temp*/
#                csrc/cuda/*.o names; default windowed_attention_*)
#   NCU_CONFIGS, NCU_KERNELS  the profile stage's ncu configs (default: paper 1M) and kernel-name
#              regex (default: attention_(fwd|bwd))
#   T_BUILD, T_TEST, T_SANITIZE, T_TIMING, T_BENCH, T_MODEL  per-stage time limits [s]
# Files: $OUT/device_run.tar.gz (all logs, JSON, plots) and $OUT/summary.txt.
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/cuda_tests.sh
OUT=${OUT:-$PWD/benchmarks/out}
LOG=$OUT/run
mkdir -p "$LOG"
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
PY=${PY:-python3}
stages=("$@")
[ ${#stages[@]} -eq 0 ] && stages=(build test sanitize timing bench model)
summary() { echo "$*" | tee -a "$OUT/summary.txt"; }
pack() { tar -czf "$OUT/device_run.tar.gz" -C "$OUT" run; }
has() { local s; for s in "${stages[@]}"; do [ "$s" = "$1" ] && return 0; done; return 1; }

summary "date $(date -u +%FT%TZ)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$LOG/gpu.txt" 2>&1
summary "gpu $(cat "$LOG/gpu.txt")"
$PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a "$OUT/summary.txt"

if has build; then
    t0=$(date +%s)
    if MAX_JOBS=${MAX_JOBS:-16} timeout "${T_BUILD:-300}" $PY setup.py build_ext --inplace > "$LOG/build.log" 2>&1; then
        summary "build ok in $(( $(date +%s) - t0 )) s"
    else
        summary "build FAILED"; tail -40 "$LOG/build.log"
    fi
fi
# Shard $2 of $1 of the test ids on stdin: balanced by the durations the committed JUnit XML
# files record (scripts/deal_shards.py), else (no Python result) dealt round-robin.
deal_ids() {
    local n=$1 i=$2 ids out
    ids=$(cat)
    if out=$($PY scripts/deal_shards.py --shards "$n" --index "$i" \
            benchmarks/results/*/tests*.xml <<< "$ids" 2> /dev/null) && [ -n "$out" ]; then
        echo "$out"
    else
        awk -v n="$n" -v i="$i" 'NR % n == i' <<< "$ids"
    fi
}
# One pytest run over the ids $3 with a time limit of $2 s into $LOG/$1.log and $LOG/$1.xml,
# its last line into the summary and its failures on stdout.
run_tests() {  # NAME LIMIT IDS [ORDER]: ORDER=args runs IDS in their order (tests/conftest.py)
    local name=$1 limit=$2 ids=$3 order=${4:-} ptimeout=""
    $PY -c "import pytest_timeout" 2>/dev/null && ptimeout="--timeout=120"
    # shellcheck disable=SC2086
    CROSSDEPTH_OPS_TEST_ORDER=$order timeout "$limit" $PY -m pytest -v --tb=short \
        -p no:cacheprovider $ids $ptimeout \
        --junitxml="$LOG/$name.xml" > "$LOG/$name.log" 2>&1
    summary "$name rc=$? $(tail -1 "$LOG/$name.log")"
    grep -E "(FAILED|ERROR)" "$LOG/$name.log" | grep -v "^FAILED\|^ERROR" | head -30
}
if has test; then
    t_end=$(( $(date +%s) + ${T_TEST:-400} ))
    if [ -n "${TESTS_FIRST:-}" ]; then  # the pending tests, in a run of their own, in their order
        run_tests tests_first "${T_TEST:-400}" "$TESTS_FIRST" args
        pack
    fi
    left=$(( t_end - $(date +%s) ))
    rest=${TESTS:-$CUDA_TESTS}
    # with TESTS_FIRST, an empty TESTS means every test was pending
    if [ -n "${TESTS_FIRST:-}" ] && [ -z "${TESTS:-}" ]; then rest=; fi
    if [ "$left" -gt 0 ] && [ -n "${rest// /}" ]; then
        shards=${TEST_SHARDS:-1}
        ids=
        if [ "$shards" -gt 1 ]; then
            ids=$(tr -s ' ' '\n' <<< "$rest" | grep .)
            # paths (not every entry a test id): collect their ids
            # shellcheck disable=SC2086
            if grep -qv '::' <<< "$ids"; then ids=$(test_ids $rest); fi
        fi
        if [ -z "${ids:-}" ]; then
            run_tests tests "$left" "$rest"
        else  # the ids dealt to $shards pytest runs side by side on the one GPU (deal_ids)
            threads=$(( $(nproc) / shards ))
            [ "$threads" -ge 1 ] || threads=1
            for i in $(seq 0 $(( shards - 1 ))); do
                (export OMP_NUM_THREADS=$threads
                 run_tests "tests_s$i" "$left" \
                     "$(deal_ids "$shards" "$i" <<< "$ids" | tr '\n' ' ')") &
            done
            wait
        fi
    fi
    pack
fi
if has sanitize && [ -f scripts/sanitize.py ]; then
    for tool in ${SAN_TOOLS:-memcheck racecheck}; do
        timeout "${T_SANITIZE:-120}" compute-sanitizer --tool "$tool" --error-exitcode 9 $PY scripts/sanitize.py --ops \
            > "$LOG/sanitize_$tool.log" 2>&1
        summary "sanitize $tool rc=$? $(grep -E 'ERROR SUMMARY' "$LOG/sanitize_$tool.log" | tail -1)"
    done
    pack
fi
if has timing; then
    OUT=$LOG timeout "${T_TIMING:-120}" $PY benchmarks/cuda_timing.py > "$LOG/timing.log" 2>&1
    summary "timing rc=$?"
    tail -5 "$LOG/timing.log"
    pack
fi
# ncu with the arguments after $3 on launches 3-4 of the kernels matching $2 in three plain steps
# of scripts/profile_cuda.py at config $3, stopped after $1 seconds (the profile and ncusrc
# stages).
ncu_steps() {
    local limit=$1 regex=$2 cfg=$3
    shift 3
    timeout "$limit" ncu --kernel-name "regex:$regex" --launch-skip 2 --launch-count 2 "$@" \
        $PY scripts/profile_cuda.py --configs "$cfg" --plain 3
}
if has profile; then
    timeout "${T_PROFILE:-120}" $PY scripts/profile_cuda.py --out "$LOG" ${PROFILE_ARGS:-} > "$LOG/profile.log" 2>&1
    summary "profile rc=$?"
    grep -E "^== |attention|radix|Onesweep|kernel" "$LOG/profile.log" | cut -c1-200 | head -60
    if command -v ncu > /dev/null; then
        for cfg in ${NCU_CONFIGS:-paper 1M}; do
            ncu_steps "${T_NCU:-90}" "${NCU_KERNELS:-attention_(fwd|bwd)}" "$cfg" \
                --section SpeedOfLight --section Occupancy --section LaunchStats \
                --section WarpStateStats --section MemoryWorkloadAnalysis \
                --section SchedulerStats > "$LOG/ncu_$cfg.log" 2>&1
            summary "ncu $cfg rc=$?"
        done
    fi
    pack
fi
if has ncusrc; then
    # where the kernels' warps wait, by SASS instruction and by source line: ncu's PC sampling
    # (SourceCounters, WarpStateStats; the build has -lineinfo) on launches 3-4 of NCU_KERNELS
    # (default attention_bwd: the second step's two backward passes), each launch's SASS page
    # exported and summarised (scripts/ncu_source_summary.py), by instruction and, through an
    # nvdisasm -g listing of the built objects NCU_OBJECTS (made while ncu runs; it stays in
    # /tmp, 30-90 MB), by source line. ncu's own CUDA-line page came back without its metric
    # columns (H100, 2026-12-23), so it is not exported.
    if command -v ncu > /dev/null; then
        lst=/tmp/ncu_listing.sass
        cuda_bin=${CUDA_HOME:-/usr/local/cuda}/bin
        objdump=$(command -v cuobjdump || echo "$cuda_bin/cuobjdump")
        disasm=$(command -v nvdisasm || echo "$cuda_bin/nvdisasm")
        (
            : > "$lst"
            for o in $(ls build/temp*/csrc/cuda/${NCU_OBJECTS:-windowed_attention_*}.o 2> /dev/null); do
                d=$(mktemp -d)
                (cd "$d" && "$objdump" -xelf all "$OLDPWD/$o" > /dev/null 2>&1)
                for c in "$d"/*.cubin; do
                    [ -f "$c" ] && "$disasm" -g -c "$c" >> "$lst" 2> /dev/null
                done
                rm -rf "$d"
            done
        ) &
        lst_pid=$!
        for cfg in ${NCU_CONFIGS:-4x}; do
            rep=$LOG/ncu_src_$cfg
            ncu_steps "${T_NCU:-120}" "${NCU_KERNELS:-attention_bwd}" "$cfg" \
                --section LaunchStats --section WarpStateStats --section SourceCounters \
                --import-source yes -f -o "$rep" > "$rep.log" 2>&1
            summary "ncu source $cfg rc=$?"
            f=$(ls "$rep".ncu-rep* 2> /dev/null | head -1)
            [ -n "$f" ] || continue
            ncu -i "$f" --page details > "${rep}_details.txt" 2>&1
            wait "$lst_pid" 2> /dev/null
            summary "listing $(grep -c '^\.text\.' "$lst" 2> /dev/null) functions"
            for l in 0 1; do
                x=${rep}_l${l}_sass
                ncu -i "$f" --page source --csv --print-source sass --launch-skip "$l" \
                    --launch-count 1 > "$x.csv" 2> "$x.err"
                $PY scripts/ncu_source_summary.py "$x.csv" --listing "$lst" > "$x.txt" 2>&1
                summary "ncu source $cfg launch $l rc=$? $(sed -n 3p "$x.txt")"
                grep -A12 "^by source line" "$x.txt" | cut -c1-160
            done
            # the report itself only where it can come back (16 MiB a file, all.tar.gz)
            [ "$(stat -c %s "$f")" -gt 8000000 ] && rm -f "$f"
        done
    else
        summary "ncusrc: no ncu"
    fi
    pack
fi
if has public; then
    timeout "${T_PUBLIC:-120}" $PY scripts/profile_public.py --config "${PUBLIC_CONFIG:-paper}" --out "$LOG" > "$LOG/public.log" 2>&1
    summary "public rc=$?"
    head -16 "$LOG/public.log"
    pack
fi
# report NAME LIMIT_S OUT_DIR TAIL ARGS...: one benchmarks.report run, logged to $LOG/NAME.log
report() {
    local name=$1 limit=$2 dir=$3 lines=$4
    shift 4
    timeout "$limit" $PY -m benchmarks.report --device cuda --out "$dir" --no-progress "$@" \
        > "$LOG/$name.log" 2>&1
    summary "$name rc=$?"
    tail -"$lines" "$LOG/$name.log"
    pack
}
if has bench; then
    # shellcheck disable=SC2086
    report report "${T_BENCH:-540}" "$LOG" 60 ${BENCH_ARGS:-}
    # a second report (e.g. the Flex methods alone), in $LOG/report2; merge the two with
    # python -m benchmarks.report --from-json (a run stopped at its limit leaves
    # report_partial.json)
    # shellcheck disable=SC2086
    [ -n "${BENCH2_ARGS:-}" ] && report report2 "${T_BENCH2:-300}" "$LOG/report2" 30 $BENCH2_ARGS
fi
if has model && [ -f benchmarks/bench_model_memory.py ]; then
    timeout "${T_MODEL:-120}" $PY -m benchmarks.bench_model_memory --out "$LOG/model_memory.json" > "$LOG/model_memory.log" 2>&1
    summary "model memory rc=$?"
    tail -20 "$LOG/model_memory.log"
fi
pack
cat "$OUT/summary.txt"
