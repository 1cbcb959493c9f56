"""The mutation check of tests/mutations.py: its table is current, and each mutation is caught.

The full check (one pytest run per mutation on a scratch copy, a few minutes on two cores)
is marked slow; ``-m "not slow"`` leaves it out. The table check is instant and always runs.
"""

from __future__ import annotations

import pytest

from .mutations import MUTATIONS, ROOT, run_mutations


def test_mutation_table_is_current() -> None:
    names = [m.name for m in MUTATIONS]
    assert len(set(names)) == len(names)
    for m in MUTATIONS:
        text = (ROOT / m.path).read_text()
        assert text.count(m.original) == 1, f"{m.name}: snippet not found once in {m.path}"
        assert m.mutated != m.original and m.tests, m.name
        for test in m.tests:
            path, _, function = test.partition("::")
            assert (ROOT / path).is_file(), test
            name = function.split("[")[0]
            assert f"def {name}(" in (ROOT / path).read_text(), test


@pytest.mark.slow
def test_every_mutation_is_caught_by_every_named_test() -> None:
    results = run_mutations()
    missed = {r.mutation.name: r.missed for r in results if r.missed}
    assert not missed, f"tests that passed with a mutation in: {missed}"
