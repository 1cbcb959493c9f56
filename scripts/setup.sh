#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with torch and crossdepth_ops installed
# (editable, no build isolation, so the extension builds against the torch in the venv when
# that torch is a CUDA build and nvcc is found; otherwise the CPU backends install alone),
# with the extras the README's two commands need: test, bench, warp (the Warp backend) and train
# (kornia, for the training losses), and
# Triton where torch has none.
#   TORCH_SPEC   the torch requirement to install when the venv has none (default torch==2.13.0,
#                the CPU build; pick a CUDA build on a GPU machine)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/pip install -q "$TORCH_SPEC"
fi
.venv/bin/pip install -q "setuptools>=77" wheel
# A CPU torch has no Triton of its own: the version its tests were run with (the Triton
# backend's CPU tests use Triton's interpreter); a CUDA torch keeps the Triton it depends on.
if ! .venv/bin/python -c "import triton" 2>/dev/null; then
    .venv/bin/pip install -q "triton==3.7.1"
fi
.venv/bin/pip install -q --no-build-isolation -e ".[test,bench,warp,train]"
.venv/bin/python -c "import crossdepth_ops as c, torch; print('crossdepth_ops', c.__version__, 'torch', torch.__version__, 'backends on cpu:', c.available_backends(torch.device('cpu')))"
