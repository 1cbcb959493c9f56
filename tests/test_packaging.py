"""Packaging: the sdist carries the extension's sources, an isolated wheel build needs no torch,
and the library works without the optional warp-lang.

The sdist is built without build isolation from this tree with the venv's (CPU) torch, which
is how a CPU machine builds it: no extension is configured, so everything under csrc/ must
come in through MANIFEST.in. scripts/build_cuda_check.sh compiles the extension from such an
sdist; here only its contents are checked.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tree_files(folder: str) -> set[str]:
    """Paths (relative to the repository root) of the files under ``folder``."""
    return {str(path.relative_to(ROOT)) for path in (ROOT / folder).rglob("*") if path.is_file()}


@pytest.fixture(scope="module")
def sdist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sdist of this tree, built with ``python -m build --sdist --no-isolation``."""
    out = tmp_path_factory.mktemp("sdist")
    result = subprocess.run(
        [sys.executable, "-m", "build", "--sdist", "--no-isolation", "--outdir", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    (archive,) = out.glob("crossdepth_ops-*.tar.gz")
    return archive


def _members(archive: Path) -> set[str]:
    """Paths in the sdist relative to its top folder (crossdepth_ops-<version>/)."""
    with tarfile.open(archive) as tar:
        names = [member.name for member in tar.getmembers() if member.isfile()]
    return {name.split("/", 1)[1] for name in names if "/" in name}


def test_sdist_holds_every_source_of_the_extension(sdist):
    members = _members(sdist)
    csrc = _tree_files("csrc")
    # the headers the kernels cannot build without, and one file of each kind
    assert {"csrc/ops.h", "csrc/cuda/fastdiv.h"} <= csrc
    assert all(any(name.endswith(ext) for name in csrc) for ext in (".cpp", ".cu", ".cuh"))
    assert sorted(csrc - members) == []


def test_sdist_holds_the_package_docs_and_build_files(sdist):
    members = _members(sdist)
    package = {name for name in _tree_files("crossdepth_ops") if name.endswith(".py")}
    docs = _tree_files("docs")
    assert docs, "docs/ is empty"
    expected = {"LICENSE", "README.md", "pyproject.toml", "setup.py", "MANIFEST.in"}
    assert sorted((package | docs | expected) - members) == []


def test_isolated_wheel_from_the_sdist_is_pure_python(sdist, tmp_path):
    """``pip wheel`` with build isolation (pip's default) from the unpacked sdist: the isolated
    build environment gets setuptools and wheel only, never a torch, so the extension is skipped
    with the one-line hint and the wheel is the pure-Python package."""
    with tarfile.open(sdist) as tar:
        tar.extractall(tmp_path / "src", filter="data")
    (source,) = (tmp_path / "src").iterdir()
    out = tmp_path / "wheel"
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-v", "-w", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    log = result.stdout + result.stderr
    if result.returncode != 0 and "satisfies the requirement setuptools" in log:
        pytest.skip("no package index reachable for the isolated build environment's setuptools")
    assert result.returncode == 0, log
    assert "building without the CUDA extension (no torch in the build environment" in log, log
    assert "pip install --no-build-isolation ." in log, log
    (wheel,) = out.glob("crossdepth_ops-*.whl")
    assert wheel.name.endswith("-py3-none-any.whl"), wheel.name
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert {"crossdepth_ops/__init__.py", "crossdepth_ops/backends/warp/__init__.py"} <= names
    assert not [name for name in names if name.endswith(".so") or name.startswith("csrc/")]


NO_WARP = textwrap.dedent("""
    import importlib, pkgutil, sys
    sys.modules["warp"] = None  # what importlib sees without warp-lang: import warp fails

    import torch
    import crossdepth_ops as cdo
    from crossdepth_ops.ops import registry
    from crossdepth_ops.rigs import make_rig

    # no module of the package but the Warp backend's needs warp at import time
    names = [m.name for m in pkgutil.walk_packages(cdo.__path__, "crossdepth_ops.", lambda n: 0)]
    needs_warp = []
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as error:
            if error.name == "warp":
                needs_warp.append((name, str(error)))
    assert needs_warp == [
        ("crossdepth_ops.backends.warp", "warp-lang is not installed: pip install "
         "'warp-lang>=1.19' (the extra crossdepth_ops[warp])")
    ], needs_warp

    cpu = torch.device("cpu")
    reason = cdo.backend_unavailable_reason("warp", cpu)
    assert "pip install 'warp-lang>=1.19' (the extra crossdepth_ops[warp])" in reason, reason
    assert "warp" not in cdo.available_backends(cpu)
    assert registry.resolve_backend("auto", cpu) == "torch"
    try:
        registry.resolve_backend("warp", cpu)
    except RuntimeError as error:
        assert "crossdepth_ops[warp]" in str(error), error
    else:
        raise AssertionError("backend='warp' resolved without warp-lang")

    points, image_id, frame_id = make_rig("paper", seed=0).packed()
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(points.shape[0], 2, 8, generator=g) for _ in range(3))
    results = []
    for backend in ("auto", "torch"):
        grid = cdo.build_grid(points, image_id, frame_id=frame_id, n_frames=1, backend=backend)
        results.append(cdo.windowed_attention(q, k, v, grid, backend=backend))
    assert torch.equal(results[0], results[1])
    assert sys.modules["warp"] is None
    print("OK")
""")


def test_library_works_without_warp_lang():
    """With ``import warp`` failing: every module but the Warp backend's imports, the Warp
    backend is unavailable with the install hint, and ``auto`` runs the torch backend on CPU."""
    env = {key: val for key, val in os.environ.items() if key != "CROSSDEPTH_OPS_BACKEND"}
    result = subprocess.run(
        [sys.executable, "-c", NO_WARP], capture_output=True, text=True, timeout=300, env=env
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip().endswith("OK"), result.stdout
