"""Build script: the pure-Python package always, the C++/CUDA extension when it can be built.

The extension ``crossdepth_ops._C`` is built against the torch of the build environment, so
it is built only where that torch is the user's own: without build isolation
(``pip install --no-build-isolation .``), with a CUDA build of torch and nvcc (``CUDA_HOME``),
or with ``FORCE_CUDA=1`` (needs torch, not a visible nvcc). A default, isolated build has no
torch (pyproject.toml's build requirements name none), so it builds the pure-Python package
and says how to get the extension. ``TORCH_CUDA_ARCH_LIST`` selects the targets (default
"8.0;9.0": sm_80 and sm_90 machine code). The CUDA library headers that ATen's CUDA headers
include (cusparse.h, cublas_v2.h, ...) are taken from the toolkit when it has them, else from
the ``nvidia/cu*/include`` folders of torch's pip dependencies.
"""

from __future__ import annotations

import glob
import os

from setuptools import setup

HINT = "for the CUDA extension, build against your CUDA torch: pip install --no-build-isolation ."


def _skip(reason: str) -> tuple[list, dict]:
    print(f"crossdepth_ops: building without the CUDA extension ({reason}); {HINT}")
    return [], {}


def _sources() -> list[str]:
    """Every .cpp and .cu file under csrc/, relative to this file (setuptools wants them so)."""
    root = os.path.dirname(os.path.abspath(__file__))
    found = glob.glob("csrc/**/*.cpp", root_dir=root, recursive=True)
    found += glob.glob("csrc/**/*.cu", root_dir=root, recursive=True)
    return sorted(found)


def _cuda_extensions() -> tuple[list, dict]:
    force = os.environ.get("FORCE_CUDA", "0") == "1"
    try:
        import torch
        from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CUDAExtension
    except ImportError:
        if force:
            raise RuntimeError(
                "FORCE_CUDA=1 needs torch in the build environment: "
                "pip install --no-build-isolation ."
            ) from None
        return _skip("no torch in the build environment, e.g. pip's build isolation")
    if not force and torch.version.cuda is None:
        return _skip(f"torch {torch.__version__} is not a CUDA build")
    if not force and CUDA_HOME is None:
        return _skip("nvcc not found: set CUDA_HOME")
    sources = _sources()
    if not sources:
        return _skip("no csrc/ sources in this tree")
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "8.0;9.0")
    root = os.path.dirname(os.path.abspath(__file__))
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
