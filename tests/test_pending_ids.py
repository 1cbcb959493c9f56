"""scripts/cuda_tests.sh's pending_ids: which collected test ids a pending list names (whole
ids, or a test function's id for all its parametrizations), in the list's order, and the rest
with -v; and tests/conftest.py's CROSSDEPTH_OPS_TEST_ORDER=args, which runs them in that
order (scripts/device_run.sh sets it for the pending ids)."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IDS = ["tests/a.py::t[paper-1]", "tests/a.py::t[4x-2]", "tests/a.py::u", "tests/a.py::tt[x]",
       "tests/b.py::t[paper-1]"]


# pending_ids is a bash function of awk
needs_bash_awk = pytest.mark.skipif(
    shutil.which("bash") is None or shutil.which("awk") is None, reason="needs bash and awk"
)


def _select(tmp_path: Path, listing: str, *flag: str) -> list[str]:
    pending = tmp_path / "pending.txt"
    pending.write_text(listing)
    r = subprocess.run(["bash", "-c", '. scripts/cuda_tests.sh; pending_ids "$@"', "_",
                        str(pending), *flag], cwd=ROOT, input="\n".join(IDS) + "\n",
                       capture_output=True, text=True, check=True)
    return r.stdout.split()


@needs_bash_awk
def test_function_ids_stand_for_their_parametrizations(tmp_path):
    listing = "# a comment\ntests/a.py::t\n\ntests/a.py::u\ntests/b.py::t[paper-1]\n"
    chosen = _select(tmp_path, listing)
    # t's two parametrizations, u, and b's whole id; not tt (a longer name) or b's other file
    assert chosen == ["tests/a.py::t[paper-1]", "tests/a.py::t[4x-2]", "tests/a.py::u",
                      "tests/b.py::t[paper-1]"]
    assert _select(tmp_path, listing, "-v") == ["tests/a.py::tt[x]"]
    # a whole id selects only itself
    assert _select(tmp_path, "tests/a.py::t[4x-2]\n") == ["tests/a.py::t[4x-2]"]


@needs_bash_awk
def test_listed_ids_come_in_the_lists_order(tmp_path):
    # b's id listed first, then t's function, then u: that order, each id once (t[4x-2] is
    # listed whole as well), whatever order the collected ids come in
    listing = "tests/b.py::t[paper-1]\ntests/a.py::t\ntests/a.py::t[4x-2]\ntests/a.py::u\n"
    assert _select(tmp_path, listing) == [
        "tests/b.py::t[paper-1]",
        "tests/a.py::t[paper-1]",
        "tests/a.py::t[4x-2]",
        "tests/a.py::u",
    ]
    assert _select(tmp_path, listing, "-v") == ["tests/a.py::tt[x]"]


def test_order_by_args_ranks_whole_ids_and_functions():
    spec = importlib.util.spec_from_file_location("_conftest", ROOT / "tests" / "conftest.py")
    conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conftest)
    order_by_args = conftest.order_by_args
    nodeids = ["f.py::r[a]", "f.py::r[b]", "f.py::s[a]", "f.py::q", "f.py::other"]
    # q first, then s's whole id, then r's function (both params, in collected order)
    assert order_by_args(nodeids, ["f.py::q", "f.py::s[a]", "f.py::r"]) == [3, 2, 0, 1, 4]
    # a whole id ranks before its own function's place where listed earlier
    assert order_by_args(nodeids, ["f.py::r", "f.py::r[b]"]) == [0, 1, 2, 3, 4]
    assert order_by_args(nodeids, ["f.py::r[b]", "f.py::r"]) == [1, 0, 2, 3, 4]


def _collected(args: list[str], order: str | None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "CROSSDEPTH_OPS_TEST_ORDER"}
    if order:
        env["CROSSDEPTH_OPS_TEST_ORDER"] = order
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "--co", "-q", "-p", "no:cacheprovider", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return [line for line in r.stdout.split("\n") if "::" in line]


def test_test_order_args_undoes_the_rig_fixtures_grouping():
    """The device runs' pending ids (CROSSDEPTH_OPS_TEST_ORDER=args, scripts/device_run.sh):
    pytest groups the tests of the module-scoped rig fixture by its parameter and runs them
    first; with the variable set they run in the order the command line names them. The
    CUDA test files collect on any machine (their tests skip without a GPU)."""
    f = "tests/test_cuda_backend.py::"
    args = [
        f + "test_tiled_forward_heads_per_block[400-10-4-48-5]",
        f + "test_tiled_eight_warps_match_reference_on_rigs[4x-1f-dtype1]",
        f + "test_all_tokens_in_one_cell",
        f + "test_tiled_forward_matches_reference_on_rigs",
    ]
    grouped = _collected(args, None)
    ordered = _collected(args, "args")
    assert sorted(grouped) == sorted(ordered) and len(ordered) > 3 + 1
    # pytest's own order: test_all_tokens_in_one_cell after the 4x rig's ids of the function
    assert grouped[:3] != args[:3]
    assert ordered[:3] == args[:3]
    assert all(i.startswith(args[3] + "[") for i in ordered[3:])
