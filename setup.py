"""Build script: the pure-Python package always, the C++/CUDA extension when it can be built.

The extension ``crossdepth_ops._C`` is built when torch is a CUDA build and nvcc is found
(``CUDA_HOME``), or when ``FORCE_CUDA=1``. ``CROSSDEPTH_OPS_SKIP_CUDA=1`` skips it.
``TORCH_CUDA_ARCH_LIST`` selects the targets (default "8.0;9.0": sm_80 and sm_90 machine code).
The CUDA library headers that ATen's CUDA headers include (cusparse.h, cublas_v2.h, ...) are
taken from the toolkit when it has them, else from the ``nvidia/cu*/include`` folders of
torch's pip dependencies.
"""

from __future__ import annotations

import glob
import os

from setuptools import setup


def _cuda_extensions() -> tuple[list, dict]:
    if os.environ.get("CROSSDEPTH_OPS_SKIP_CUDA", "0") == "1":
        return [], {}
    try:
        import torch
        from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CUDAExtension
    except ImportError:
        return [], {}
    force = os.environ.get("FORCE_CUDA", "0") == "1"
    if not force and (torch.version.cuda is None or CUDA_HOME is None):
        print("crossdepth_ops: no CUDA torch or no nvcc found; installing the CPU backends only")
        return [], {}
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "8.0;9.0")
    root = os.path.dirname(os.path.abspath(__file__))
    sources = sorted(glob.glob(os.path.join("csrc", "*.cpp")))
    sources += sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu")))
    if not sources:
        return [], {}
    include_dirs = [os.path.join(root, "csrc")]
    # System includes come after the toolkit's -I path, so the toolkit's own runtime headers
    # win and only what it lacks is taken from the pip packages.
    system_includes: list[str] = []
    if not os.path.exists(os.path.join(CUDA_HOME or "", "include", "cusparse.h")):
        site = os.path.dirname(os.path.dirname(torch.__file__))
        system_includes = sorted(glob.glob(os.path.join(site, "nvidia", "cu*", "include")))
    isystem = [flag for d in system_includes for flag in ("-isystem", d)]
    ext = CUDAExtension(
        name="crossdepth_ops._C",
        sources=sources,
        include_dirs=include_dirs,
        extra_compile_args={
            "cxx": ["-O3", *isystem],
            # No fast math: cylinder_bin must round like the CPU reference (its file also
            # spells every rounding with __*_rn intrinsics, which no flag can contract).
            "nvcc": ["-O3", "--expt-relaxed-constexpr", "-lineinfo", *isystem],
        },
    )
    return [ext], {"build_ext": BuildExtension.with_options(no_python_abi_suffix=True)}


ext_modules, cmdclass = _cuda_extensions()
setup(ext_modules=ext_modules, cmdclass=cmdclass)
