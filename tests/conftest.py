"""Shared fixtures: the backends to test on this machine."""

from __future__ import annotations

import os

import pytest
import torch

from crossdepth_ops.ops.registry import BACKENDS, backend_unavailable_reason

CPU = torch.device("cpu")


def backend_params(device: torch.device = CPU) -> list:
    """One pytest param per backend; unavailable ones are skipped with the reason."""
    params = []
    for name in BACKENDS:
        reason = backend_unavailable_reason(name, device)
        marks = [pytest.mark.skip(reason=reason)] if reason else []
        params.append(pytest.param(name, marks=marks, id=name))
    return params


@pytest.fixture(params=backend_params())
def cpu_backend(request) -> str:
    """Each backend that runs on the CPU."""
    return request.param


@pytest.fixture(scope="module")
def layout_op():
    """torch.ops.crossdepth_ops.cuda_tiled_layout, or a skip where the extension is absent."""
    lib = os.environ.get("CROSSDEPTH_OPS_CUDA_LIB")
    if lib:  # a path given must load: an error here is a failure, not a skip
        torch.ops.load_library(lib)
    else:
        from crossdepth_ops.backends import cuda  # noqa: F401  (registers the ops if built)
    op = getattr(torch.ops.crossdepth_ops, "cuda_tiled_layout", None)
    if op is None and lib:
        pytest.fail(f"CROSSDEPTH_OPS_CUDA_LIB={lib} loaded, but holds no cuda_tiled_layout")
    if op is None:
        pytest.skip("the C++/CUDA extension is not built (or CROSSDEPTH_OPS_CUDA_LIB not set)")
    return op


def order_by_args(nodeids: list[str], args: list[str]) -> list[int]:
    """The order that runs `nodeids` as the command line `args` names them: item indices,
    sorted (stably) by the first arg that names each item, as a whole id or as its test
    function's id without parameters; items no arg names keep their place after the others.

    Args:
        nodeids: the collected items' node ids, in pytest's order (length N).
        args: the command line's test ids or function ids.

    Returns:
        A permutation of range(N).
    """
    first: dict[str, int] = {}
    for i, a in enumerate(args):
        first.setdefault(a, i)

    def rank(k: int) -> int:
        nodeid = nodeids[k]
        return min(first.get(nodeid, len(args)), first.get(nodeid.split("[", 1)[0], len(args)))

    return sorted(range(len(nodeids)), key=rank)


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With CROSSDEPTH_OPS_TEST_ORDER=args, run the tests in the order the command line names
    them (the device runs' pending lists: quick ids first), undoing pytest's grouping by the
    module-scoped rig fixture's parameter (its grids are built again where the order splits
    them)."""
    if os.environ.get("CROSSDEPTH_OPS_TEST_ORDER") != "args":
        return
    order = order_by_args([it.nodeid for it in items], list(config.args))
    items[:] = [items[k] for k in order]
