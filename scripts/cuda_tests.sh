# The CUDA test files of the device runs, in the order they run (sourced by device_run.sh,
# device_ab.sh and device_next.sh; TESTS overrides it where those take TESTS), and
# test_ids PATHS...: their test ids, one a line (none where collecting fails; $PY's pytest).
# shellcheck disable=SC2034
CUDA_TESTS="tests/test_cuda_backend.py tests/test_cuda_random.py tests/test_cuda_layout.py"
test_ids() {
    # shellcheck disable=SC2068
    ${PY:-python3} -m pytest --co -q -p no:cacheprovider $@ 2> /dev/null | grep '::'
}
