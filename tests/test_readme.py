"""The README's Python examples run as written, and what it promises a new user is there."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, re.S)
# The two set-up commands, word for word (the project's entry points for a new clone).
SETUP_COMMANDS = (
    "bash scripts/setup.sh && .venv/bin/python -m benchmarks.report",
    "bash scripts/setup.sh && .venv/bin/python -m pytest -q tests",
)
PERF_START = "<!-- perf-table:start -->"
PERF_END = "<!-- perf-table:end -->"


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index):
    exec(compile(BLOCKS[index], f"README.md block {index}", "exec"), {})


@pytest.mark.parametrize("command", SETUP_COMMANDS)
def test_readme_gives_the_setup_command(command):
    lines = [line.strip() for line in TEXT.splitlines()]
    assert command in lines


def test_readme_perf_table_has_one_marked_table():
    assert TEXT.count(PERF_START) == 1 and TEXT.count(PERF_END) == 1
    table = TEXT.split(PERF_START, 1)[1].split(PERF_END, 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("|")]
    assert len(rows) >= 3, "expected a header, a separator and at least one row"
    assert set(rows[1]) <= set("|-: ")


def test_readme_links_point_at_files_of_the_repository():
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", TEXT)
    local = [t for t in targets if "://" not in t]
    assert local, "expected links to the docs"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing
