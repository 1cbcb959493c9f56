#!/usr/bin/env bash
# A/B of two kernel versions on one GPU in one device call: the tree as it is (A) against
# the tree with one or more patches applied in order (B), so that both are timed on the same
# card.
#   bash scripts/device_ab.sh scripts/patches/a.patch [scripts/patches/b.patch]
# Builds A and B in copies under /tmp (at the same time, half the cores each), runs TESTS
# (default: scripts/cuda_tests.sh's CUDA_TESTS) on B, then benchmarks/cuda_timing.py on A, B,
# A, B (CUDA_TIMING_CONFIGS, default paper,4x,1M), and prints a table of the medians.
#   TESTS, T_BUILD, T_TEST, T_TIMING, SAN_TOOLS, T_SANITIZE  as in scripts/device_run.sh
#   AB_SANITIZE=1     also run compute-sanitizer (SAN_TOOLS) on A and B while B's tests run
#   AB_CONFIGS2       configs of the second A/B pair (default: those of the first; none:
#                     no second pair)
#   AB_AFTER="stages" then run scripts/device_run.sh with these stages (e.g. "bench") in the
#                     faster tree: B where B's tests passed and its summed medians of
#                     the AB_SCORE terms are lower, else A; its files land under $OUT/run
#                     as device_run.sh leaves them.
#   AB_SCORE          the timings summed for the winner, "config:key ..." of
#                     timing_cuda.json (default "paper:pipeline_ms 4x:fwd_ms 4x:bwd_ms")
#   AB_RETEST_A=0     where A wins because B's tests failed, do not add A's tests to AB_AFTER
# Files: $OUT/device_ab.tar.gz (logs, the four timing JSONs) and $OUT/ab_summary.txt.
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/cuda_tests.sh
[ $# -ge 1 ] || { echo "usage: device_ab.sh PATCH [PATCH ...]"; exit 2; }
patches=()
for p in "$@"; do patches+=("$(realpath "$p")"); done
OUT=${OUT:-$PWD/benchmarks/out}
LOG=$OUT/ab
mkdir -p "$LOG"
export PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export CUDA_TIMING_CONFIGS=${CUDA_TIMING_CONFIGS:-paper,4x,1M}
PY=${PY:-python3}
jobs=$(( $(nproc) / 2 > 0 ? $(nproc) / 2 : 1 ))
summary() { echo "$*" | tee -a "$OUT/ab_summary.txt"; }
pack() { tar -czf "$OUT/device_ab.tar.gz" -C "$OUT" ab; }

summary "date $(date -u +%FT%TZ) gpu $(nvidia-smi --query-gpu=name --format=csv,noheader 2>&1)"
for v in A B; do
    rm -rf "/tmp/ab_$v" && mkdir -p "/tmp/ab_$v"
    tar --exclude=./build --exclude=./benchmarks/out --exclude="./.venv*" -cf - . \
        | tar -xf - -C "/tmp/ab_$v"
done
for p in "${patches[@]}"; do
    if ! (cd /tmp/ab_B && { patch -p1 --no-backup-if-mismatch < "$p" || git apply "$p"; }) \
            >> "$LOG/patch.log" 2>&1; then
        summary "patch FAILED: $p"; cat "$LOG/patch.log"; exit 1
    fi
    summary "applied $p"
done
for v in A B; do
    (cd "/tmp/ab_$v" && MAX_JOBS=$jobs timeout "${T_BUILD:-300}" $PY setup.py build_ext --inplace \
        > "$LOG/build_$v.log" 2>&1; echo $? > "$LOG/build_$v.rc") &
done
wait
for v in A B; do summary "build $v rc=$(cat "$LOG/build_$v.rc")"; done
# The sanitizers: device_run.sh's stage in each tree (logs under $LOG/san_A/run, $LOG/san_B/run).
if [ "${AB_SANITIZE:-0}" = 1 ]; then
    for v in A B; do
        OUT=$LOG/san_$v bash "/tmp/ab_$v/scripts/device_run.sh" sanitize > /dev/null 2>&1 &
    done
fi
# shellcheck disable=SC2086
(cd /tmp/ab_B && PYTHONPATH=/tmp/ab_B timeout "${T_TEST:-400}" $PY -m pytest -q --tb=short \
    -p no:cacheprovider ${TESTS:-$CUDA_TESTS} > "$LOG/tests_B.log" 2>&1)
tests_rc=$?
summary "tests B rc=$tests_rc $(tail -1 "$LOG/tests_B.log")"
wait
for v in A B; do
    grep "^sanitize" "$LOG/san_$v/summary.txt" 2>/dev/null | sed "s/^/$v: /" \
        | tee -a "$OUT/ab_summary.txt"
done
pack
configs1=$CUDA_TIMING_CONFIGS
for run in A1 B1 A2 B2; do
    v=${run:0:1}
    if [ "$run" = A2 ]; then
        [ "${AB_CONFIGS2:-}" = none ] && break
        export CUDA_TIMING_CONFIGS=${AB_CONFIGS2:-$configs1}
    fi
    mkdir -p "$LOG/$run"
    (cd "/tmp/ab_$v" && PYTHONPATH=/tmp/ab_$v OUT=$LOG/$run timeout "${T_TIMING:-120}" \
        $PY benchmarks/cuda_timing.py > "$LOG/$run/timing.log" 2>&1)
    summary "timing $run rc=$?"
    pack
done
$PY - "$LOG" <<'EOF' | tee -a "$OUT/ab_summary.txt"
import json, sys
from pathlib import Path
log = Path(sys.argv[1])
runs = {r: json.loads((log / r / "timing_cuda.json").read_text())
        for r in ("A1", "B1", "A2", "B2") if (log / r / "timing_cuda.json").exists()}
# the pipeline's times first, then every other time the runs hold (each variant's kernels)
keys = ["grid_ms", "fwd_ms", "bwd_ms", "pipeline_ms", "pipeline_graph_ms", "sdpa_fwdbwd_ms"]
for d in runs.values():
    for cfg in d.values():
        if isinstance(cfg, dict):
            keys += [k for k in cfg if k.endswith("_ms") and k not in keys]
print(f"{'config':8} {'metric':18} " + " ".join(f"{r:>9}" for r in runs))
for config in ("paper", "2x", "4x", "1M"):
    for key in keys:
        vals = [runs[r].get(config, {}).get(key) for r in runs]
        if any(isinstance(x, (int, float)) for x in vals):
            cells = " ".join(f"{x:9.4g}" if isinstance(x, (int, float)) else f"{'-':>9}"
                             for x in vals)
            print(f"{config:8} {key:18} {cells}")
EOF
pack
if [ -n "${AB_AFTER:-}" ]; then
    winner=$($PY - "$LOG" "$tests_rc" "${AB_SCORE:-paper:pipeline_ms 4x:fwd_ms 4x:bwd_ms}" <<'EOF'
import json, statistics, sys
from pathlib import Path
log, tests_rc, terms = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3].split()
def score(v):
    vals = []
    for r in (v + "1", v + "2"):
        f = log / r / "timing_cuda.json"
        if f.exists():
            d = json.loads(f.read_text())
            try:
                vals.append(sum(d[c][k] for c, k in (t.split(":") for t in terms)))
            except (KeyError, TypeError):
                pass
    return statistics.median(vals) if vals else float("inf")
a, b = score("A"), score("B")
print("B" if tests_rc == 0 and b < a else "A")
print(f"score A {a:.4g} ms, B {b:.4g} ms, tests B rc={tests_rc}", file=sys.stderr)
EOF
)
    after=$AB_AFTER
    # B's tests cover B only; A's code is then untested in this call.
    [ "$winner" = A ] && [ "$tests_rc" != 0 ] && [ "${AB_RETEST_A:-1}" = 1 ] && after="test $after"
    summary "after: $after in tree $winner"
    # shellcheck disable=SC2086
    OUT=$OUT bash "/tmp/ab_$winner/scripts/device_run.sh" $after
fi
