"""scripts/cuda_tests.sh's pending_ids: which collected test ids a pending list names (whole
ids, or a test function's id for all its parametrizations), and the rest with -v."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IDS = ["tests/a.py::t[paper-1]", "tests/a.py::t[4x-2]", "tests/a.py::u", "tests/a.py::tt[x]",
       "tests/b.py::t[paper-1]"]


def _select(tmp_path: Path, listing: str, *flag: str) -> list[str]:
    pending = tmp_path / "pending.txt"
    pending.write_text(listing)
    r = subprocess.run(["bash", "-c", '. scripts/cuda_tests.sh; pending_ids "$@"', "_",
                        str(pending), *flag], cwd=ROOT, input="\n".join(IDS) + "\n",
                       capture_output=True, text=True, check=True)
    return r.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("awk") is None,
                    reason="needs bash and awk")
def test_function_ids_stand_for_their_parametrizations(tmp_path):
    listing = "# a comment\ntests/a.py::t\n\ntests/a.py::u\ntests/b.py::t[paper-1]\n"
    chosen = _select(tmp_path, listing)
    # t's two parametrizations, u, and b's whole id; not tt (a longer name) or b's other file
    assert chosen == ["tests/a.py::t[paper-1]", "tests/a.py::t[4x-2]", "tests/a.py::u",
                      "tests/b.py::t[paper-1]"]
    assert _select(tmp_path, listing, "-v") == ["tests/a.py::tt[x]"]
    # a whole id selects only itself
    assert _select(tmp_path, "tests/a.py::t[4x-2]\n") == ["tests/a.py::t[4x-2]"]
