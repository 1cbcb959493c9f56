# The CUDA test files of the device runs, in the order they run (sourced by device_run.sh,
# device_ab.sh and device_next.sh; TESTS overrides it where those take TESTS).
# shellcheck disable=SC2034
CUDA_TESTS="tests/test_cuda_backend.py tests/test_cuda_random.py tests/test_cuda_layout.py"
