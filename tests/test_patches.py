"""The kernel patches waiting for a GPU run (scripts/patches/*.patch; scripts/device_next.sh
applies them on the device with PATCHES=...) still apply to this tree."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATCHES = sorted((ROOT / "scripts" / "patches").glob("*.patch"))


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git (git apply --check)")
@pytest.mark.parametrize("patch", PATCHES, ids=lambda p: p.name)
def test_patch_applies(patch: Path) -> None:
    r = subprocess.run(["git", "apply", "--check", str(patch)], cwd=ROOT, capture_output=True,
                       text=True, check=False)
    assert r.returncode == 0, f"{patch.name} no longer applies: {r.stderr}"
