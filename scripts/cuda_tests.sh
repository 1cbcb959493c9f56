# The CUDA test files of the device runs, in the order they run (sourced by device_run.sh,
# device_ab.sh and device_next.sh; TESTS overrides it where those take TESTS), and
# test_ids PATHS...: their test ids, one a line (none where collecting fails; $PY's pytest).
# shellcheck disable=SC2034
CUDA_TESTS="tests/test_cuda_backend.py tests/test_cuda_random.py tests/test_cuda_layout.py"
test_ids() {
    # shellcheck disable=SC2068
    ${PY:-python3} -m pytest --co -q -p no:cacheprovider $@ 2> /dev/null | grep '::'
}
# pending_ids FILE [-v]: the test ids on stdin that FILE lists (with -v: those it does not).
# A line of FILE is a whole id, or a test function's id without parameters
# (path::test_name), which stands for every parametrization of it; # starts a comment.
# The listed ids come in FILE's order (a function's parametrizations in stdin's order), each
# once; with -v, in stdin's order.
pending_ids() {
    awk -v invert="${2:-}" '
        NR == FNR { if ($0 != "" && $0 !~ /^#/ && !($0 in want)) want[$0] = ++n
                    next }
        {
            base = $0; sub(/\[.*$/, "", base)
            hit = ($0 in want) ? want[$0] : ((base in want) ? want[base] : 0)
            if (invert == "-v") { if (!hit) print; next }
            if (hit && !($0 in seen)) { seen[$0] = 1; got[hit] = got[hit] $0 "\n" }
        }
        END { if (invert != "-v") for (i = 1; i <= n; ++i) printf "%s", got[i] }
    ' "$1" -
}
