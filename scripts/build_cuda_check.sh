#!/usr/bin/env bash
# CI build check of the C++/CUDA extension, from the sdist: build the sdist as a user would
# (python -m build, isolated: no torch in its build environment, so the extension's sources get
# in through MANIFEST.in alone), unpack it, compile and link crossdepth_ops._C from the unpacked
# sources against a CUDA build of torch (no GPU needed), then run the extension's host-only
# tests (tests/test_cuda_layout.py) against that library.
# Idempotent: reuses the venv and ninja's object files (the sdist unpacks to the same folder,
# with the sources' own modification times).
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
  "$venv/bin/pip" install "torch==${CUDA_TORCH_VERSION:-2.14.1}"
fi
if ! "$venv/bin/python" -c "import build, ninja, numpy, pytest, setuptools, wheel" 2>/dev/null; then
  "$venv/bin/pip" install build ninja numpy pytest setuptools wheel
fi

cd "$repo"
# Build folders of their own (under the ignored build/) keep any other build untouched.
check=$repo/build/cuda-check
rm -rf "$check/sdist"
mkdir -p "$check"
"$venv/bin/python" -m build --sdist --outdir "$check/sdist" "$repo" >"$check/sdist.log" 2>&1 \
  || { cat "$check/sdist.log" >&2; echo "build_cuda_check: the sdist build failed" >&2; exit 1; }
tar -xzf "$check"/sdist/crossdepth_ops-*.tar.gz -C "$check/sdist"
src=$(ls -d "$check"/sdist/crossdepth_ops-*/)
echo "build_cuda_check: sdist $(ls "$check"/sdist/*.tar.gz), $(find "$src/csrc" -type f | wc -l) files under csrc/"
(cd "$src" && "$venv/bin/python" setup.py build_ext --build-temp "$check/temp" \
  --build-lib "$check/lib")
so=$(ls "$check"/lib/crossdepth_ops/_C*.so)
# Link check: load the library and find every operator that the sources define (the
# m.def("name(...)") calls of their TORCH_LIBRARY blocks).
"$venv/bin/python" - "$so" "$src/csrc" <<'PY'
import pathlib
import re
import sys

import torch

torch.ops.load_library(sys.argv[1])
sources = sorted(pathlib.Path(sys.argv[2]).rglob("*.cpp"))
names = [n for f in sources for n in re.findall(r'm\.def\(\s*"(\w+)\(', f.read_text())]
assert names, f"no m.def(...) operator definitions found in {sys.argv[2]}"
for name in names:
    print(getattr(torch.ops.crossdepth_ops, name).default._schema)
PY
# The extension's host-only tests (the tiled kernels' launch layout: no tensors, no device),
# against this library and this torch.
PYTHONPATH="$repo" CROSSDEPTH_OPS_CUDA_LIB="$so" "$venv/bin/python" -m pytest -q \
  -p no:cacheprovider tests/test_cuda_layout.py
echo "build_cuda_check: OK ($so, $(( $(date +%s) - start )) s, arch ${TORCH_CUDA_ARCH_LIST})"
