#!/usr/bin/env bash
# CI build check of the C++/CUDA extension: compile and link crossdepth_ops._C against a
# CUDA build of torch (no GPU needed), then run its host-only tests (tests/test_cuda_layout.py).
# Idempotent: reuses the venv and ninja's object files.
#
#   scripts/build_cuda_check.sh
#
# Environment (defaults in brackets):
#   CUDA_VENV             venv holding the CUDA torch [<repo>/.venv-cuda]; created when missing
#   CUDA_TORCH_VERSION    torch version installed into a new venv [2.14.1]
#   CUDA_HOME             CUDA toolkit with nvcc [/usr/local/cuda-13.0]
#   TORCH_CUDA_ARCH_LIST  targets ["8.0;9.0"]
#   MAX_JOBS              parallel compile jobs [2]
set -euo pipefail

start=$(date +%s)
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${CUDA_VENV:-$repo/.venv-cuda}
export CUDA_HOME=${CUDA_HOME:-/usr/local/cuda-13.0}
export PATH="$CUDA_HOME/bin:$PATH"
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-8.0;9.0}
export MAX_JOBS=${MAX_JOBS:-2}

# Free-space preflight: a new venv holds the CUDA torch (about 5.5 GB) and nvcc's
# intermediate files need about 1 GB more. A full disk otherwise shows up as an nvcc
# "No space left on device" deep inside the ninja log.
need_gb=2
[ -x "$venv/bin/python" ] || need_gb=8
for dir in "$(dirname "$venv")" "${TMPDIR:-/tmp}"; do
  free_gb=$(( $(df -Pk "$dir" | awk 'NR == 2 {print $4}') / 1048576 ))
  if [ "$free_gb" -lt "$need_gb" ]; then
    echo "build_cuda_check: $dir has ${free_gb} GB free; the build needs ${need_gb} GB" \
      "(a CUDA torch venv and nvcc's temporary files). Free some space and rerun." >&2
    exit 1
  fi
done

if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
if ! "$venv/bin/python" -c "import torch, sys; sys.exit(torch.version.cuda is None)" 2>/dev/null; then
  "$venv/bin/pip" install "torch==${CUDA_TORCH_VERSION:-2.14.1}" numpy ninja setuptools wheel pytest
fi

cd "$repo"
# A separate build folder per venv keeps the lead's CPU build (if any) untouched.
"$venv/bin/python" setup.py build_ext --build-temp build/cuda-check-temp \
  --build-lib build/cuda-check-lib
so=$(ls build/cuda-check-lib/crossdepth_ops/_C*.so)
# Link check: load the library and find the seven operators.
"$venv/bin/python" - "$so" <<'PY'
import sys
import torch
torch.ops.load_library(sys.argv[1])
for name in ("cylinder_bin", "bucket_sort", "window_neighbors", "windowed_attention_fwd",
             "windowed_attention_fwd_tiled",
             "windowed_attention_bwd", "windowed_attention_bwd_tiled"):
    print(getattr(torch.ops.crossdepth_ops, "cuda_" + name).default._schema)
PY
# The extension's host-only tests (the tiled kernels' launch layout: no tensors, no device),
# against this library and this torch.
PYTHONPATH="$repo" CROSSDEPTH_OPS_CUDA_LIB="$repo/$so" "$venv/bin/python" -m pytest -q \
  -p no:cacheprovider tests/test_cuda_layout.py
echo "build_cuda_check: OK ($so, $(( $(date +%s) - start )) s, arch ${TORCH_CUDA_ARCH_LIST})"
